"""The Deep Bayesian ICP covariance network: definition, LDL Gaussian, MC-dropout inference,
the model files and the forms the node runs.

    network.py    CovarianceNet, NetworkConfig, configs `paper`, `realtime` and `fast`
    layers.py     set conv / flow embedding / set upconv / feature propagation, MCDropout
    neighbours.py fixed-seed sampling, ball query, kNN, gather (torch ops)
    gaussian.py   LDL <-> covariance, Gaussian NLL
    inference.py  mc_dropout_predict and the paper's combined covariance
    model_file.py the exported model file: TorchScript save / load, metadata, sha256 manifest
    checkpoint.py the training checkpoint file
    loader.py     load_network, the one way a stored network is read; select_runtime
    runtime.py    the compiled form the node runs; aot.py its AOTInductor artefact
"""
from dbicp_ros.model.model_file import ExportedModel, ModelIntegrityError, export_model, load_model
from dbicp_ros.model.gaussian import (covariance_to_ldl, gaussian_nll_ldl, ldl_to_covariance,
                                      unit_lower_triangular)
from dbicp_ros.model.inference import MCDropoutPrediction, combine_mc_samples, mc_dropout_predict
from dbicp_ros.model.network import (CONFIGS, DROPOUT_MASKS, INPUT_ALIGNMENTS, PAPER_CONFIG, REALTIME_CONFIG, STAGES,
                                     CovarianceNet, NetworkConfig, aligning_transform, build_model, count_parameters,
                                     input_alignment, motion_features, network_config, network_from_weights,
                                     widen_for_motion)

__all__ = [
    "ExportedModel", "ModelIntegrityError", "export_model", "load_model",
    "CONFIGS", "DROPOUT_MASKS", "INPUT_ALIGNMENTS", "PAPER_CONFIG", "REALTIME_CONFIG", "STAGES", "CovarianceNet",
    "MCDropoutPrediction", "NetworkConfig", "aligning_transform", "build_model", "combine_mc_samples",
    "count_parameters", "covariance_to_ldl", "gaussian_nll_ldl", "input_alignment", "ldl_to_covariance",
    "mc_dropout_predict", "motion_features", "network_config", "network_from_weights", "unit_lower_triangular",
    "widen_for_motion",
]

"""The AOTInductor artefact of a model file (dbicp_ros/model/aot.py): one real build of a
tiny exported network (about a minute on two shared cores; skipped only when there is no
C++ compiler), used by the runtime, checked at load and refused when it does not match."""
from __future__ import annotations

import json
import shutil
import warnings

import numpy as np
import pytest
import torch

from dbicp_ros import cli
from dbicp_ros.commands.exit_codes import EXIT_USAGE
from dbicp_ros.covariance.learned import LearnedCovariance
from dbicp_ros.errors import ConfigError, ModelError
from dbicp_ros.model import load_model
from dbicp_ros.model import aot
from dbicp_ros.model.runtime import check_pair, dropout_layers, dropout_off
from dbicp_ros.registration import ICPConfig
from test_model_runtime import _export, _pair, _trained_like
from tiny_network import TINY

N = 3
CONFIG = ICPConfig(num_samples=300)

try:
    COMPILER = aot.find_cpp_compiler()
    NO_COMPILER = None
except ConfigError as error:
    COMPILER, NO_COMPILER = None, str(error)
needs_compiler = pytest.mark.skipif(COMPILER is None, reason=f"no C++ compiler: {NO_COMPILER}")


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """(model path, sidecar path): a tiny model with its artefact for N beside it. It reads
    the pair's motion (head_reads_motion, weights drawn), so that the artefact is checked on
    every input the network has."""
    folder = tmp_path_factory.mktemp("aot_model")
    network = _trained_like(TINY.replace(head_reads_motion=True))
    with torch.no_grad():
        network.head.context_map.weight.normal_(0.0, 1.0)
    path = _export(folder, network)
    module, metadata = load_model(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sidecar = aot.build_artefact(module, metadata, N, folder)
    return path, sidecar


def _copy(built, tmp_path):
    """The model, its manifest and its artefact in a folder of their own (to tamper with)."""
    path, sidecar = built
    for item in path.parent.iterdir():
        if item.is_file():
            shutil.copy2(item, tmp_path / item.name)
    return tmp_path / path.name, tmp_path / sidecar.name


@needs_compiler
def test_the_runtime_uses_the_artefact_and_computes_the_compiled_forms_function(built):
    path, sidecar = built
    recorded = json.loads(sidecar.read_text())
    assert recorded["model_sha256"] == load_model(path)[1]["model_sha256"] and recorded["mc_samples"] == N
    assert recorded["torch"] == torch.__version__ and recorded["cpu_capability"] == aot.cpu_capability()
    assert sidecar.name == aot.artefact_stem(recorded["model_sha256"], N) + ".json"
    ahead = LearnedCovariance(path, CONFIG, mc_samples=N, warmup=False, model_runtime="auto")
    compiled = LearnedCovariance(path, CONFIG, mc_samples=N, warmup=False, model_runtime="compiled")
    assert ahead.runtime == "aot" and ahead.describe()["runtime"] == "aot"
    assert isinstance(ahead.module, aot.AotInferenceNetwork) and compiled.runtime == "compiled"
    points = aot.artefact_points(ahead.metadata)  # icp num_samples 300: the shapes it is built for
    reading, reference, T_hat = (x.numpy().astype(np.float64) for x in check_pair(ahead.metadata, points))
    # Dropout on (what runs): SPD, the same output for the same seed, another for another.
    one, again, other = (ahead.predict(reading, reference, T_hat, seed) for seed in (5, 5, 6))
    for estimate in (one, other):
        np.testing.assert_allclose(estimate.cov, estimate.cov.T, rtol=0, atol=1e-15 * np.abs(estimate.cov).max())
        assert np.linalg.eigvalsh(estimate.cov).min() > 0.0
    np.testing.assert_array_equal(one.cov, again.cov)
    assert not np.array_equal(one.cov, other.cov)
    assert ahead.module.aot_fallbacks == 0 and ahead.runtime_fallbacks == 0
    # Dropout off: the runtime's path (levels reused from the previous reading) with the
    # artefact's dropout-free twin gives the compiled form's covariances.
    ahead.module.aot = torch._inductor.aoti_load_package(str(sidecar.parent / recorded["files"]["check"]["name"]))
    with dropout_off(dropout_layers(compiled.module.compiled)):
        for first, second in ((reading, reference), (reference + 0.01, reading)):
            expected = compiled.predict(first, second, T_hat, 1)
            got = ahead.predict(first, second, T_hat, 1)
            np.testing.assert_allclose(got.cov, expected.cov, rtol=1e-4, atol=1e-4 * np.abs(expected.cov).max())
            np.testing.assert_allclose(got.mean, expected.mean, rtol=1e-4, atol=1e-4 * np.abs(expected.mean).max())
    assert ahead.module.levels_reused == 1 and ahead.module.aot_fallbacks == 0
    # Another N, or a cloud outside the exported shapes: the TorchScript form, counted.
    small = [x.numpy().astype(np.float64) for x in _pair(n=100)]
    ahead.predict(*small, 2)
    assert ahead.module.aot_fallbacks == 1 and ahead.runtime_fallbacks == 1  # on /diagnostics


@needs_compiler
def test_a_tampered_artefact_is_refused_and_auto_falls_back(built, tmp_path):
    path, sidecar = _copy(built, tmp_path)
    library = tmp_path / json.loads(sidecar.read_text())["files"]["predict"]["name"]
    data = bytearray(library.read_bytes())
    data[len(data) // 2] ^= 0xFF  # one byte changed
    library.write_bytes(bytes(data))
    estimator = LearnedCovariance(path, CONFIG, mc_samples=N, warmup=False, model_runtime="auto")
    assert estimator.runtime.startswith("compiled (AOTInductor artefact not used: ")
    assert "does not have the sha256 its sidecar records" in estimator.runtime
    with pytest.raises(ModelError, match="model_runtime aot: .*sha256 its sidecar records"):
        LearnedCovariance(path, CONFIG, mc_samples=N, warmup=False, model_runtime="aot")


@needs_compiler
def test_an_artefact_of_another_model_or_n_is_refused(built, tmp_path):
    path, sidecar = _copy(built, tmp_path)
    estimator = LearnedCovariance(path, CONFIG, mc_samples=N + 1, warmup=False, model_runtime="auto")
    assert "no AOTInductor artefact" in estimator.runtime and f"N = {N + 1}" in estimator.runtime
    recorded = json.loads(sidecar.read_text())
    recorded["model_sha256"] = "0" * 64
    sidecar.write_text(json.dumps(recorded))
    estimator = LearnedCovariance(path, CONFIG, mc_samples=N, warmup=False, model_runtime="auto")
    assert "does not match" in estimator.runtime and "model_sha256 '0000" in estimator.runtime
    assert estimator.runtime.startswith("compiled (") and estimator.module.__class__.__name__ == "InferenceNetwork"
    assert estimator.runtime_fallbacks is None  # no artefact runs: nothing to count


def test_aot_without_an_artefact_is_a_model_error_and_the_command_needs_a_model(tmp_path, capsys):
    path = _export(tmp_path, _trained_like())
    with pytest.raises(ModelError, match="model_runtime aot: no AOTInductor artefact"):
        LearnedCovariance(path, CONFIG, mc_samples=N, warmup=False, model_runtime="aot")
    with pytest.raises(ConfigError, match="model_runtime must be one of"):
        LearnedCovariance(path, CONFIG, mc_samples=N, warmup=False, model_runtime="fast")
    assert cli.main(["compile-model", "--model", str(tmp_path / "absent.pt"), "--mc-samples", "3"]) == EXIT_USAGE
    assert cli.main(["compile-model", "--model", str(path), "--mc-samples", "0"]) == EXIT_USAGE
    assert "--mc-samples must be >= 1" in capsys.readouterr().err


def test_no_compiler_is_a_config_error_naming_it(monkeypatch):
    monkeypatch.setattr(torch._inductor.config.cpp, "cxx", ("no-such-c++-compiler",))
    monkeypatch.delenv("CXX", raising=False)
    with pytest.raises(ConfigError, match="C\\+\\+ compiler"):
        aot.find_cpp_compiler()

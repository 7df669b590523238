"""An AOTInductor artefact of a verified model file: the compiled form's
`predict_with_levels` (dbicp_ros/model/runtime.py) exported with `torch.export` and compiled
ahead of time to a shared library on THIS machine, for one N.

Everything after both clouds' sampling and grouping is compiled, with N and the point counts
(`artefact_points`) static; other inputs run the TorchScript form (`aot_fallbacks`). The
library is native code for this CPU's capability and torch build, so it is built where it
runs (`dbicp compile-model`) and never shipped; its sidecar (STEM.json) records the model's
sha256, N, the torch version and the CPU capability, and `load_artefact` uses it only when
all four match, both files have their sha256 and its dropout-free twin (STEM.check.pt2)
reproduces the compiled form on the check pair (ModelError otherwise). Files, the load
check and the dropout masks: docs/architecture.md.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import tempfile
import time
import warnings
from pathlib import Path
from typing import Optional, Sequence, Tuple

import torch
from torch import Tensor, nn

from dbicp_ros.files import atomic_write_json, file_sha256
from dbicp_ros.errors import ConfigError, ModelError
from dbicp_ros.model.runtime import (CHECK_POINTS, CHECK_SEED, InferenceNetwork, check_pair, compile_for_inference,
                                     dropout_layers, dropout_off, inference_network, output_mismatch)

ARTEFACT_FORMAT = "dbicp_ros-aotinductor-1"
# Folder of artefacts besides the model's own (default of `dbicp compile-model --out`).
CACHE_ENV = "DBICP_AOT_CACHE"
LEVEL_NAMES = ("order1", "idx_sa1", "idx_sa2")


class WithLevels(nn.Module):
    """forward(reading, reference, T_hat, reading_levels, reference_levels) =
    network.predict_with_levels(..., num_samples, -1): N fixed, no seed (what is exported)."""

    def __init__(self, network: nn.Module, num_samples: int):
        super().__init__()
        self.network, self.num_samples = network, int(num_samples)

    def forward(self, reading, reference, T_hat, reading_levels, reference_levels):
        return self.network.predict_with_levels(reading, reference, T_hat, reading_levels, reference_levels,
                                                self.num_samples, -1)


def artefact_points(metadata: dict) -> int:
    """The point count of both clouds the artefact is built for: the model's
    icp_config.num_samples (the node's sampling; CHECK_POINTS when the metadata has none),
    clipped to the model's input range."""
    icp = metadata.get("icp_config") or {}
    inputs = metadata.get("input") or {}
    points = int(icp.get("num_samples") or CHECK_POINTS)
    return int(min(max(points, inputs.get("min_points", 1)), inputs.get("max_points", points)))


def cpu_capability() -> str:
    """The CPU capability torch dispatches to on this machine (e.g. "AVX2")."""
    return str(torch.backends.cpu.get_cpu_capability())


def artefact_stem(model_sha256: str, mc_samples: int) -> str:
    """aot-<sha256[:16]>-n<N>-torch<version>-<capability> (characters other than letters,
    digits, '.' and '_' as '_')."""
    def clean(text: str) -> str:
        return re.sub(r"[^A-Za-z0-9._]", "_", text)
    return (f"aot-{model_sha256[:16]}-n{int(mc_samples)}-torch{clean(torch.__version__)}-"
            f"{clean(cpu_capability())}")


def cache_folder() -> Path:
    """$DBICP_AOT_CACHE, else $XDG_CACHE_HOME/dbicp_ros/aot, else ~/.cache/dbicp_ros/aot."""
    if os.environ.get(CACHE_ENV):
        return Path(os.environ[CACHE_ENV])
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "dbicp_ros" / "aot"


def artefact_folders(model_path) -> list[Path]:
    """Where the runtime looks for an artefact, in order: the model's folder, the cache folder."""
    return [Path(model_path).resolve().parent, cache_folder()]


def find_cpp_compiler() -> str:
    """The C++ compiler AOTInductor builds with (torch's search: $CXX, else g++), as a path.
    Raises ConfigError naming what is missing when there is none."""
    try:
        from torch._inductor.cpp_builder import get_cpp_compiler

        compiler = get_cpp_compiler()
    except Exception as error:  # noqa: BLE001 - torch raises its own types; the reason is what matters
        raise ConfigError(f"building an AOTInductor artefact needs a C++ compiler, and torch found none "
                          f"({type(error).__name__}: {str(error).splitlines()[0] if str(error) else ''}); "
                          "install g++ (e.g. apt-get install g++) or set CXX") from None
    path = shutil.which(compiler)
    if path is None:
        raise ConfigError(f"building an AOTInductor artefact needs a C++ compiler: {compiler!r} (from $CXX "
                          "or torch's default g++) is not on PATH; install g++ or set CXX")
    return path


def build_artefact(file_module, metadata: dict, mc_samples: int, folder) -> Path:
    """Build the artefact of a verified model file (`file_module`, `metadata` as load_model
    returns them) for N = `mc_samples` in `folder` (created); returns the sidecar's path.
    The compiled form is built and checked against the file first (compile_for_inference);
    the artefact is then checked as at load (`load_artefact`) before this returns.
    Raises ConfigError (no C++ compiler, bad N) or ModelError (the file's compiled form does
    not reproduce it; the export or the build fails)."""
    if isinstance(mc_samples, bool) or not isinstance(mc_samples, int) or mc_samples < 1:
        raise ConfigError(f"mc_samples must be an integer >= 1, got {mc_samples!r}")
    compiler = find_cpp_compiler()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    inference = compile_for_inference(file_module, metadata)
    network = inference_network(file_module, metadata)
    pair = check_pair(metadata, artefact_points(metadata))
    with torch.no_grad():
        inputs = (*pair, inference.compiled.cloud_levels(pair[0]), inference.compiled.cloud_levels(pair[1]))
    stem = artefact_stem(str(metadata["model_sha256"]), mc_samples)
    start = time.perf_counter()
    with tempfile.TemporaryDirectory(dir=folder) as scratch:  # nothing half-built under the final names
        predict, shapes = _export_and_compile(network, mc_samples, inputs, Path(scratch) / "predict.pt2")
        with dropout_off(dropout_layers(network)):
            check = _export_and_compile(network, mc_samples, inputs, Path(scratch) / "check.pt2")[0]
        files = {}
        for role, built in (("predict", predict), ("check", check)):
            name = f"{stem}.pt2" if role == "predict" else f"{stem}.check.pt2"
            os.replace(built, folder / name)
            files[role] = {"name": name, "sha256": file_sha256(folder / name)}
    sidecar = {"format": ARTEFACT_FORMAT, "model_sha256": str(metadata["model_sha256"]),
               "mc_samples": int(mc_samples), "torch": torch.__version__, "cpu_capability": cpu_capability(),
               "compiler": compiler, "build_s": round(time.perf_counter() - start, 1),
               "graph": "predict_with_levels with both clouds' cloud_levels given",
               "points": artefact_points(metadata), "files": files,
               "input_shapes": shapes}
    sidecar_path = atomic_write_json(folder / f"{stem}.json", sidecar)
    load_artefact(inference, metadata, mc_samples, [folder])  # the check the runtime makes
    return sidecar_path


def load_artefact(inference: InferenceNetwork, metadata: dict, mc_samples: int,
                  folders: Sequence) -> "AotInferenceNetwork":
    """The AOTInductor form of `inference` (the checked compiled form of the model whose
    metadata this is) for N = `mc_samples`, from the first of `folders` holding a matching
    sidecar, checked (module docstring). Raises ModelError with the reason when there is
    none, or it does not match, load or pass the check."""
    sha256 = str(metadata["model_sha256"])
    stem = artefact_stem(sha256, mc_samples)
    folder = next((Path(f) for f in folders if (Path(f) / f"{stem}.json").is_file()), None)
    if folder is None:
        raise ModelError(f"no AOTInductor artefact {stem}.json for this model (sha256 {sha256[:16]}..., "
                         f"N = {mc_samples}, torch {torch.__version__}, CPU {cpu_capability()}) in "
                         f"{', '.join(str(f) for f in folders)}; build one on this machine with "
                         f"`dbicp compile-model --model PT --mc-samples {mc_samples}`")
    sidecar_path = folder / f"{stem}.json"
    try:
        sidecar = json.loads(sidecar_path.read_text())
    except (OSError, ValueError) as error:
        raise ModelError(f"AOTInductor sidecar {sidecar_path} cannot be read: {error}") from None
    expected = {"format": ARTEFACT_FORMAT, "model_sha256": sha256, "mc_samples": int(mc_samples),
                "torch": torch.__version__, "cpu_capability": cpu_capability()}
    recorded = {key: sidecar.get(key) if isinstance(sidecar, dict) else None for key in expected}
    differences = [f"{key} {recorded[key]!r}, not {value!r}" for key, value in expected.items()
                   if recorded[key] != value]
    if differences:
        raise ModelError(f"AOTInductor artefact {sidecar_path} does not match: it records "
                         f"{'; '.join(differences)}; rebuild it with `dbicp compile-model`")
    models = {}
    for role in ("predict", "check"):
        entry = (sidecar.get("files") or {}).get(role) or {}
        path = folder / str(entry.get("name", ""))
        if not entry.get("name") or not path.is_file():
            raise ModelError(f"AOTInductor artefact {sidecar_path}: its {role} file {path.name or '?'} is missing")
        if file_sha256(path) != entry.get("sha256"):
            raise ModelError(f"AOTInductor artefact {path} does not have the sha256 its sidecar records "
                             "(modified after the build); rebuild it with `dbicp compile-model`")
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                models[role] = torch._inductor.aoti_load_package(str(path))
        except Exception as error:  # noqa: BLE001 - a library that does not load is a reason, not a crash
            raise ModelError(f"AOTInductor artefact {path} does not load: {_first_line(error)}") from None
    shapes = sidecar.get("input_shapes")
    pair = check_pair(metadata, artefact_points(metadata))
    compiled = inference.compiled
    try:
        with torch.no_grad():
            levels = (compiled.cloud_levels(pair[0]), compiled.cloud_levels(pair[1]))
            inputs = (*pair, *levels)
            if not accepts(shapes, inputs):
                raise ModelError(f"AOTInductor artefact {sidecar_path} does not accept the check pair's shapes")
            with dropout_off(dropout_layers(compiled)):
                reference = compiled.predict_with_levels(*inputs, int(mc_samples), CHECK_SEED)
            twin = models["check"](*inputs)
            with torch.random.fork_rng(devices=[]):  # the caller's generator state is left as it was
                torch.manual_seed(CHECK_SEED)
                outputs = models["predict"](*inputs)
    except ModelError:
        raise
    except Exception as error:  # noqa: BLE001
        raise ModelError(f"AOTInductor artefact {sidecar_path} fails on the check pair: {_first_line(error)}") from None
    mismatch = output_mismatch(reference, twin)
    if mismatch is not None:
        raise ModelError(f"AOTInductor artefact {sidecar_path} does not reproduce the compiled form's {mismatch} "
                         "with dropout off")
    if len(outputs) != 3 or [tuple(o.shape) for o in outputs] != [(6,), (6, 6), (6, 6)] or \
            not all(bool(torch.isfinite(o).all()) for o in outputs):
        raise ModelError(f"AOTInductor artefact {sidecar_path} gives no finite (6,), (6,6), (6,6) outputs on the "
                         "check pair")
    return AotInferenceNetwork(compiled, models["predict"], int(mc_samples), shapes, str(sidecar_path))


class AotInferenceNetwork(InferenceNetwork):
    """InferenceNetwork whose prediction after the levels runs the AOTInductor artefact
    (`aot`, built for N = `aot_samples`); the levels stay the TorchScript form's (reused,
    prepared beside ICP, or computed). A call with another N, inputs outside the shapes the
    artefact accepts (`input_shapes` of its sidecar), or one the artefact refuses (a
    RuntimeError: a shape relation the export assumed) runs the TorchScript form and is
    counted in `aot_fallbacks`. `artefact` is the sidecar's path."""

    def __init__(self, compiled: torch.jit.ScriptModule, aot, aot_samples: int, input_shapes, artefact: str):
        super().__init__(compiled)
        self.aot, self.aot_samples, self.input_shapes, self.artefact = aot, aot_samples, input_shapes, artefact
        self.aot_fallbacks = 0

    def _predict(self, reading_points, reference_points, T_hat, reading_levels, reference_levels,
                 num_samples: int, seed: int) -> Tuple[Tensor, Tensor, Tensor]:
        if reference_levels is None:
            reference_levels = self.compiled.cloud_levels(reference_points)
        inputs = (reading_points, reference_points, T_hat, reading_levels, reference_levels)
        if num_samples != self.aot_samples or not accepts(self.input_shapes, inputs):
            self.aot_fallbacks += 1
            return super()._predict(*inputs, num_samples, seed)
        if seed >= 0:  # the CPU generator alone: torch.manual_seed also queues CUDA, MPS and XPU
            torch.default_generator.manual_seed(seed)  # seeding with a traceback each
        try:

            mean_xi, cov_aleatoric, cov_epistemic = self.aot(*inputs[:3], *(
                {name: levels[name] for name in LEVEL_NAMES} for levels in inputs[3:]))
        except RuntimeError:  # a shape relation the export assumed and this pair breaks: the same function
            self.aot_fallbacks += 1
            return super()._predict(*inputs, num_samples, seed)
        return mean_xi, cov_aleatoric, cov_epistemic


def accepts(shapes, inputs) -> bool:
    """Whether `inputs` (reading, reference, T_hat, reading_levels, reference_levels) have
    the dtypes and shapes the artefact was exported for (`_input_shapes`)."""
    flat = _flat_inputs(inputs)
    if not isinstance(shapes, list) or len(shapes) != len(flat):
        return False
    for tensor, spec in zip(flat, shapes):
        if not isinstance(tensor, Tensor) or str(tensor.dtype) != spec.get("dtype") or \
                tensor.dim() != len(spec.get("shape", ())):
            return False
        for size, allowed in zip(tensor.shape, spec["shape"]):
            if isinstance(allowed, int):
                if size != allowed:
                    return False
            elif not (allowed[0] <= size and (allowed[1] is None or size <= allowed[1])):
                return False
    return True


def _flat_inputs(inputs) -> list:
    reading, reference, T_hat, reading_levels, reference_levels = inputs
    flat = [reading, reference, T_hat]
    for levels in (reading_levels, reference_levels):
        if not isinstance(levels, dict) or set(levels) != set(LEVEL_NAMES):
            return []
        flat += [levels[name] for name in LEVEL_NAMES]
    return flat


def _export_and_compile(network: nn.Module, mc_samples: int, inputs: tuple, package: Path):
    """(the built package's path, the accepted input shapes): `WithLevels` exported with
    the shapes of `inputs` (static: see the module docstring) and compiled by AOTInductor."""
    ordered = (*inputs[:3], {n: inputs[3][n] for n in LEVEL_NAMES}, {n: inputs[4][n] for n in LEVEL_NAMES})
    try:
        with warnings.catch_warnings(), torch.no_grad():
            warnings.simplefilter("ignore")
            exported = torch.export.export(WithLevels(network, mc_samples).eval(), ordered,
                                           strict=False)
            shapes = _input_shapes(exported)
            path = torch._inductor.aoti_compile_and_package(exported, package_path=str(package))
    except Exception as error:  # noqa: BLE001 - torch's export and build errors are many types
        raise ModelError(f"the AOTInductor export or build failed: {_first_line(error)}") from None
    return Path(path), shapes


def _input_shapes(exported) -> list[dict]:
    """Per flat user input of the exported program: dtype and shape, each size an int (fixed)
    or [min, max or None] (dynamic, torch.export's range)."""
    ranges = exported.range_constraints
    shapes = []
    for node in exported.graph.nodes:
        if node.op != "placeholder" or node.name not in exported.graph_signature.user_inputs:
            continue
        value = node.meta["val"]
        sizes = []
        for size in value.shape:
            if isinstance(size, int):
                sizes.append(int(size))
                continue
            bounds = ranges.get(size.node.expr)
            upper = None if bounds is None or not bounds.upper.is_Integer else int(bounds.upper)
            lower = 0 if bounds is None or not bounds.lower.is_Integer else int(bounds.lower)
            sizes.append([lower, upper])
        shapes.append({"dtype": str(value.dtype), "shape": sizes})
    return shapes


def _first_line(error: BaseException) -> str:
    text = str(error).strip()
    return f"{type(error).__name__}: {text.splitlines()[0] if text else ''}"


def load_or_reason(inference: InferenceNetwork, metadata: dict, mc_samples: int,
                   model_path) -> Tuple[Optional[AotInferenceNetwork], str]:
    """(the checked AOTInductor form, "aot"), or (None, why not) when there is none usable in
    artefact_folders(model_path)."""
    try:
        return load_artefact(inference, metadata, mc_samples, artefact_folders(model_path)), "aot"
    except ModelError as error:
        return None, str(error)

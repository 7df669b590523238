"""scripts/reproduce_model.py and the shipped recipes (scripts/recipes/*.yaml): each recipe
expands into the lineage of its model (data sets, every training stage chained to its parent,
the export with its calibration, the evaluations); a tiny recipe runs end to end and again
without redoing its work; a bad recipe stops with one line naming the key."""
from __future__ import annotations

import importlib.util
import shlex
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
SCRIPT = REPO / "scripts" / "reproduce_model.py"
RECIPES = REPO / "scripts" / "recipes"
TINY = REPO / "test" / "fixtures" / "recipes" / "tiny.yaml"

# v2's eight spinning training sensors, in the order their seeds were drawn (k = 0 .. 7).
V2_SENSORS = ("hdl64", "hdl32", "vlp32c", "os1_64", "os1_128", "os2_64", "hesai_xt32", "hesai_p64")
V2_TRAIN2 = ("hesai_legged", "livox_car", "livox_handheld", "os1_indoor")

# The lineage of models/v2_4.pt: stage, parent, training set groups, validation set, epochs,
# lr, lr decay, processes, the stage's own flags.
V2_4_STAGES = [
    ("v2_stage1", None, ("nn10/train",), "nn10/val", 7, 1e-3, 0.9, None, {"--config": ["fast"]}),
    ("v2_stage2", "v2_stage1", ("nn10/train", "nn10/train2"), "nn10/val", 5, 5e-4, 0.85, None, {}),
    ("v2_1", "v2_stage2", ("nn10/train", "nn10/train2"), "nn10/val", 1, 5e-5, 0.85, "2",
     {"--input-alignment": ["initial_guess"], "--dropout-start": ["regression"]}),
    ("v2_2_stage1", "v2_1", ("nn10/train", "nn10/train2", "nn10/layouts"), "nn10/val", 3, 1e-4, 0.85, "2",
     {"--input-alignment": ["initial_guess"], "--head-reads-motion": [], "--motion-lr-factor": ["10"]}),
    ("v2_2_stage2", "v2_2_stage1", ("nn10/train", "nn10/train2", "nn10/layouts"), "nn10/val", 3, 5e-5, 0.85,
     "2", {}),
    ("v2_3_stage1", "v2_2_stage2", ("nn30/train", "nn30/train2", "nn30/layouts"), "nn30/val", 4, 5e-5, 0.85,
     "2", {}),
    ("v2_3_stage2", "v2_3_stage1", ("nn30/train", "nn30/train2", "nn30/layouts"), "nn30/val", 3, 3e-5, 0.85,
     "2", {}),
    ("v2_4", "v2_3_stage2", ("nn30f/train", "nn30f/train2", "nn30f/layouts"), "nn30f/val", 3, 5e-5, 0.85,
     "2", {}),
]
REALTIME_STAGES = [
    ("stage1", None, ("hdl64/train",), "hdl64/val", 4, 1e-3, 0.9, None, {"--config": ["realtime"]}),
    ("stage2", "stage1", ("hdl64/train", "hdl64/train2"), "hdl64/val", 2, 5e-4, 0.7, "2", {}),
]


def run_script(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], cwd=REPO, capture_output=True,
                          text=True, timeout=240, check=False)


def commands(stdout: str) -> list[list[str]]:
    """The dbicp commands a run printed (`+ dbicp ...`), without an output redirection."""
    found = []
    for line in stdout.splitlines():
        if line.startswith("+ "):
            argv = shlex.split(line[2:])
            assert argv[0] == "dbicp"
            found.append(argv[1:argv.index(">")] if ">" in argv else argv[1:])
    return found


def flags(argv: list[str]) -> dict[str, list[str]]:
    """{--flag: values} of a command line (a repeated flag collects every value)."""
    parsed, flag = {}, None
    for token in argv[1:]:
        if token.startswith("--"):
            flag = token
            parsed.setdefault(flag, [])
        else:
            parsed[flag].append(token)
    return parsed


def expected_sets(work: Path, groups, names_of) -> list[str]:
    return [str(work / "data" / group / name) for group in groups for name in names_of(group)]


def v2_names(group: str) -> list[str]:
    return sorted(V2_TRAIN2 if group.endswith("train2") else V2_SENSORS)


def check_stages(cmds, work: Path, stages, names_of) -> None:
    """Each stage in order, from its parent's best.pt, on its sets, with its settings; every
    set it reads built by an earlier dataset command."""
    built = []
    trains = [c for c in cmds if c[0] == "train"]
    assert [Path(flags(c)["--out"][0]).name for c in trains] == [s[0] for s in stages]
    for argv in cmds:
        if argv[0] == "dataset":
            built.append(flags(argv)["--output"][0])
    for argv, (name, parent, groups, val, epochs, lr, decay, nproc, own) in zip(trains, stages, strict=True):
        options = flags(argv)
        position = cmds.index(argv)
        earlier = [flags(c)["--output"][0] for c in cmds[:position] if c[0] == "dataset"]
        assert options["--data"] == expected_sets(work, groups, names_of), name
        assert options["--val"] == [str(work / "data" / val)], name
        assert set(options["--data"] + options["--val"]) <= set(earlier), name
        assert options.get("--init-from") == (None if parent is None else [str(work / "runs" / parent / "best.pt")])
        assert options["--out"] == [str(work / "runs" / name)]
        assert "--resume" in options
        assert int(options["--epochs"][0]) == epochs, name
        assert float(options["--lr"][0]) == pytest.approx(lr), name
        assert float(options["--lr-decay"][0]) == pytest.approx(decay), name
        assert options.get("--nproc") == (None if nproc is None else [nproc]), name
        assert options["--batch-size"] == ["8"] and options["--val-max-pairs"] == ["400"]
        assert options["--val-mc-samples"] == ["8"]
        for flag, values in own.items():
            assert options[flag] == values, (name, flag)
        for flag in ("--config", "--input-alignment", "--dropout-start", "--head-reads-motion"):
            assert flag in own or flag not in options, (name, flag)
    assert len(built) == len(set(built))


def test_v2_4_recipe_expands_into_its_lineage(tmp_path):
    work = tmp_path / "work"
    result = run_script(RECIPES / "v2_4.yaml", "--work", work, "--dry-run")
    assert result.returncode == 0, result.stderr
    assert not work.exists()  # a dry run writes nothing
    cmds = commands(result.stdout)
    check_stages(cmds, work, V2_4_STAGES, v2_names)
    kinds = [c[0] for c in cmds]
    export_at = kinds.index("export")
    assert kinds.count("export") == 1 and max(i for i, k in enumerate(kinds) if k == "train") < export_at
    assert set(kinds[export_at + 1:]) == {"dataset", "evaluate"}
    export = flags(cmds[export_at])
    assert export["--checkpoint"] == [str(work / "runs" / "v2_4" / "best.pt")]
    assert export["--calibrate-on"] == [str(work / "data" / "nn30f" / "val"), str(work / "data" / "nn30f" / "val2")]
    assert export["--dropout-start"] == ["regression"]
    assert export["--out"] == [str(work / "v2_4.pt")]
    assert export["--note"][0].startswith("recipe v2_4 (scripts/recipes/v2_4.yaml, sha256 ")

    datasets = {flags(c)["--output"][0]: flags(c) for c in cmds if c[0] == "dataset"}
    for chain, config in (("nn10", None), ("nn30", ["scripts/recipes/chains/v2_3.yaml"]),
                          ("nn30f", ["config/covariance_node.yaml"])):
        for k, sensor in enumerate(V2_SENSORS):  # the seeds of v2's and the layout record's sets
            train = datasets[str(work / "data" / chain / "train" / sensor)]
            assert (train["--sim-sensor"], train["--sim-seed"], train["--seed"]) == \
                ([sensor], [str(100 + 10 * k)], [str(2000 + k)])
            assert train["--sim-rate"] == ["10", "20"] and train["--sim-scans"] == ["30"]
            layouts = datasets[str(work / "data" / chain / "layouts" / sensor)]
            assert (layouts["--sim-seed"], layouts["--seed"], layouts["--sim-sequences"]) == \
                ([str(500 + 10 * k)], [str(5000 + k)], ["2"])
            assert "--sim-randomise-layout" in layouts
        for name in (*(f"train/{s}" for s in V2_SENSORS), *(f"train2/{s}" for s in V2_TRAIN2),
                     *(f"layouts/{s}" for s in V2_SENSORS), "val"):
            options = datasets[str(work / "data" / chain / name)]
            assert options["--preset"] == ["v2"] and "--sim-randomise-noise" in options, name
            assert options.get("--config") == config, (chain, name)
    assert datasets[str(work / "data" / "nn10" / "val")]["--sim-seed"] == ["900"]
    evaluations = [Path(flags(c)["--json"][0]).stem for c in cmds if c[0] == "evaluate"]
    assert evaluations[:2] == ["test", "heldout"]
    for argv in (c for c in cmds if c[0] == "evaluate"):
        assert flags(argv)["--model"] == [str(work / "v2_4.pt")]


def test_realtime_recipe_expands_into_its_lineage(tmp_path):
    work = tmp_path / "work"
    out = tmp_path / "models" / "realtime.pt"
    result = run_script(RECIPES / "realtime.yaml", "--work", work, "--out", out, "--dry-run")
    assert result.returncode == 0, result.stderr
    cmds = commands(result.stdout)
    check_stages(cmds, work, REALTIME_STAGES, lambda group: [""])
    export = flags(next(c for c in cmds if c[0] == "export"))
    assert export["--checkpoint"] == [str(work / "runs" / "stage2" / "best.pt")]
    assert export["--calibrate-on"] == [str(work / "data" / "hdl64" / "val")]
    assert export["--out"] == [str(out)] and "--dropout-start" not in export
    seeds = {Path(flags(c)["--output"][0]).name: (flags(c)["--sim-seed"], flags(c)["--seed"], flags(c).get(
        "--sim-sequences")) for c in cmds if c[0] == "dataset" and "--sim-seed" in flags(c)}
    assert seeds == {"train": (["100"], ["0"], ["5"]), "val": (["900"], ["1"], None),
                     "train2": (["105"], ["3"], ["3"]), "test": (["950"], ["2"], None)}
    for argv in (c for c in cmds if c[0] == "dataset"):
        assert flags(argv)["--preset"] == ["realtime"] and "--config" not in flags(argv)


@pytest.mark.parametrize("recipe", sorted(RECIPES.glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_recipes_name_their_model_and_say_what_differs(recipe):
    data = yaml.safe_load(recipe.read_text())
    assert data["name"] == recipe.stem and (REPO / "models" / f"{recipe.stem}.pt").is_file()
    assert "current" in data["notes"] and "differ" in data["notes"]


@pytest.mark.filterwarnings("ignore:.*torch.jit.*deprecated:DeprecationWarning")
def test_tiny_recipe_runs_end_to_end_and_again_without_redoing_it(tmp_path):
    from dbicp_ros.model import load_model

    work = tmp_path / "work"
    result = run_script(TINY, "--work", work)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    kinds = [c[0] for c in commands(result.stdout)]
    assert kinds == ["dataset", "dataset", "train", "train", "export"]
    assert "# skip evaluate absent: its source test/fixtures/recipes/no_such_recording is not there" in result.stdout
    log = (work / "reproduce.log").read_text()
    assert log.count(" + dbicp ") == 5 and "--init-from " + str(work / "runs" / "first" / "best.pt") in log

    model, metadata = load_model(work / "tiny.pt")
    assert model is not None and metadata["config_name"] == "tiny"
    assert metadata["notes"]["text"].startswith("recipe tiny (test/fixtures/recipes/tiny.yaml, sha256 ")
    assert metadata["network_config"]["calibration_std_scale"] != [1.0] * 6  # calibrated on tiny/val
    assert (work / "data" / "tiny" / "train" / "manifest.json").is_file()

    again = run_script(TINY, "--work", work, "--dry-run")
    assert again.returncode == 0, again.stderr
    assert [c[0] for c in commands(again.stdout)] == ["train", "train"]  # they resume, finished
    for line in ("# skip: data set tiny/train is built", "# skip: data set tiny/val is built",
                 f"# skip: {work / 'tiny.pt'} is exported from the current checkpoint"):
        assert line in again.stdout

    # A stage whose data were built with other ICP settings than the recipe says stops.
    recipe = yaml.safe_load(TINY.read_text())
    recipe["stages"][0]["icp"]["normal_neighbours"] = 10
    wrong = tmp_path / "wrong_icp.yaml"
    wrong.write_text(yaml.safe_dump(recipe, sort_keys=False))
    stopped = run_script(wrong, "--work", work)
    assert stopped.returncode == 2
    assert "normal_neighbours is 10 in the recipe, 30 in data set" in stopped.stderr
    assert "Traceback" not in stopped.stderr


def _script_module():
    spec = importlib.util.spec_from_file_location("reproduce_model", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _tiny_with(change) -> dict:
    recipe = yaml.safe_load(TINY.read_text())
    change(recipe)
    return recipe


BAD_RECIPES = {
    "unknown top-level key": (lambda r: r.update(stagse=[]), "unknown key 'stagse'"),
    "unknown stage option": (lambda r: r["stages"][1].update({"learning-rate": 1e-3}),
                             "stages[1] (second): unknown key 'learning-rate'"),
    "missing epochs": (lambda r: r["stages"][1].pop("epochs"), "stages[1] (second): missing key 'epochs'"),
    "missing data": (lambda r: r["stages"][0].pop("data"), "stages[0]: missing key 'data'"),
    "unknown data set": (lambda r: r["stages"][1].update(val="tiny/test"), "no data set 'tiny/test'"),
    "pattern matching nothing": (lambda r: r["stages"][1].update(data=["other/*"]), "matches no data set"),
    "unknown parent": (lambda r: r["stages"][1].update(parent="zeroth"), "parent: 'zeroth' is neither"),
    "script-owned option": (lambda r: r["stages"][0].update(out="elsewhere"), "unknown key 'out' (set by"),
    "bad value": (lambda r: r["stages"][0].update(lr="fast"), "argument --lr: invalid float value: 'fast'"),
    "missing seed": (lambda r: r["datasets"]["tiny"]["sets"]["val"].pop("seed"),
                     "datasets.tiny.sets.val: missing key 'seed'"),
    "missing calibration": (lambda r: r["export"].pop("calibrate-on"), "export: missing key 'calibrate-on'"),
}


@pytest.mark.parametrize("case", sorted(BAD_RECIPES))
def test_a_bad_recipe_stops_with_one_line_naming_the_key(case, tmp_path, capsys):
    change, message = BAD_RECIPES[case]
    recipe = tmp_path / "bad.yaml"
    recipe.write_text(yaml.safe_dump(_tiny_with(change), sort_keys=False))
    assert _script_module().main([str(recipe), "--work", str(tmp_path / "work"), "--dry-run"]) == 2
    captured = capsys.readouterr()
    assert "+ dbicp" not in captured.out and not (tmp_path / "work").exists()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], captured.err
    assert lines[0].startswith(f"reproduce_model.py: error: {recipe}: ")


def test_a_bad_recipe_exits_2_without_a_traceback(tmp_path):
    recipe = tmp_path / "bad.yaml"
    recipe.write_text(TINY.read_text().replace("  - name: second", "  - name: second\n    epoch: 3", 1))
    result = run_script(recipe, "--work", tmp_path / "work")
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr.strip().splitlines() == [
        (f"reproduce_model.py: error: {recipe}: stages[1] (second): unknown key 'epoch' "
         "(not an option of dbicp train)")]
    duplicate = tmp_path / "duplicate.yaml"
    duplicate.write_text(TINY.read_text().replace("    epochs: 1\n", "    epochs: 1\n    epochs: 2\n", 1))
    result = run_script(duplicate, "--work", tmp_path / "work")
    assert result.returncode == 2 and "key 'epochs' given twice" in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1

#!/usr/bin/env python3
"""Reproduce a model from its recipe (scripts/recipes/NAME.yaml) with the current code.

    python scripts/reproduce_model.py scripts/recipes/v2_4.yaml --work DIR [--out PATH] [--dry-run]

The recipe is data; this script turns it into `dbicp` commands and runs them from the
repository root, in order: the data sets each step needs (`dbicp dataset`), the training
stages (`dbicp train --resume`, each from its parent), the export with its calibration
(`dbicp export --calibrate-on`) and the evaluations (`dbicp evaluate`). Every command is
printed and appended to WORK/reproduce.log; --dry-run prints them and runs nothing.

Running it again continues where it stopped: a data set this script finished with the same
options is kept, every stage resumes from its last.pt (a finished one returns at once), and
an export or evaluation newer than its input is kept.

Recipe keys. Options are `dbicp` flags without the dashes; a list gives a flag several
values (or repeats a repeatable flag), true a bare flag, null leaves the option out.
  name                 the model's name (the default output is WORK/NAME.pt)
  description, notes   text: what the model is; how this recipe differs from the record
  datasets             {GROUP: {options: {...}, sets: {SET: {...}}}}: the data set GROUP/SET
                       is built into WORK/data/GROUP/SET with `dbicp dataset` and the group's
                       options updated by the set's; every set gives its `seed`
  defaults             {train: {...}, evaluate: {...}}: options of every stage / evaluation
  stages               a list; each: name, data (set names or shell patterns such as
                       nn10/train/*, which expand to the matching names sorted), val, parent
                       (scratch, an earlier stage's name, or a model file; default: the
                       stage before, scratch for the first), icp (ICP settings the stage's
                       data must have been built with, checked before it trains), notes, and
                       `dbicp train` options, of which epochs, lr and batch-size are required
  export               calibrate-on (set names) and `dbicp export` options; the checkpoint is
                       the last stage's best.pt
  evaluate             a list; each: name, data (one set) and `dbicp evaluate` options;
                       written to WORK/eval/NAME.json and .txt. An evaluation whose set reads
                       a --source that is not there (a shared real set) is skipped.
Relative paths in options are relative to the repository root.

Exit codes: 0 done; 2 a bad recipe or arguments (one line naming the key); 3 a stage stopped
at --max-minutes (run the same command again to continue); otherwise the failing command's.
"""
from __future__ import annotations

import argparse
import contextlib
import datetime
import fnmatch
import functools
import hashlib
import io
import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import yaml

from dbicp_ros import cli  # the dbicp parser: which options each command takes

REPO = Path(__file__).resolve().parent.parent

DBICP = [sys.executable, "-m", "dbicp_ros.cli"]
BUILT_MARKER = "recipe_options.json"  # written into a data set folder once it is complete
EXIT_BAD_RECIPE, EXIT_STOPPED = 2, 3

TOP_KEYS = {"name", "description", "notes", "datasets", "defaults", "stages", "export", "evaluate"}
REQUIRED_TOP_KEYS = ("name", "datasets", "stages", "export")
STAGE_KEYS = {"name", "data", "val", "parent", "icp", "notes"}
REQUIRED_STAGE_OPTIONS = ("epochs", "lr", "batch-size")
# Options this script sets itself, per command.
OWN_OPTIONS = {"dataset": {"output"}, "train": {"data", "val", "init-from", "out", "resume", "max-minutes"},
               "export": {"checkpoint", "out", "note"}, "evaluate": {"data", "model", "json"}}
NAME = re.compile(r"[A-Za-z0-9_.-]+(/[A-Za-z0-9_.-]+)*")


class RecipeError(Exception):
    """A recipe that cannot be run; the message names the key."""


class Step:
    """One dbicp command of the plan. kind: dataset, train, export or evaluate."""

    def __init__(self, kind: str, name: str, argv: list[str], stdout: Path | None = None, **extra):
        self.kind, self.name, self.argv, self.stdout, self.extra = kind, name, argv, stdout, extra

    def display(self) -> str:
        text = shlex.join(["dbicp", *self.argv])
        return f"{text} > {shlex.quote(str(self.stdout))}" if self.stdout else text


# -- reading the recipe -------------------------------------------------------------------

class _UniqueKeyLoader(yaml.SafeLoader):
    """YAML's safe loader that refuses a key given twice in one mapping (YAML would keep the
    last silently); keys merged in with `<<:` may be overridden."""

    def construct_mapping(self, node, deep=False):
        seen = set()
        for key_node, _ in node.value:
            if key_node.tag == "tag:yaml.org,2002:merge":
                continue
            key = self.construct_object(key_node, deep=True)
            if key in seen:
                raise RecipeError(f"line {key_node.start_mark.line + 1}: key {key!r} given twice")
            seen.add(key)
        return super().construct_mapping(node, deep)


def load_recipe(path: Path) -> dict:
    try:
        recipe = yaml.load(path.read_text(), Loader=_UniqueKeyLoader)
    except OSError as error:
        raise RecipeError(f"cannot read it: {error.strerror}") from None
    except yaml.YAMLError as error:
        raise RecipeError(f"not valid YAML: {' '.join(str(error).split())}") from None
    if not isinstance(recipe, dict):
        raise RecipeError("a recipe is a mapping of keys (name, datasets, stages, export, ...)")
    check_keys(recipe, TOP_KEYS, "the recipe")
    for key in REQUIRED_TOP_KEYS:
        if key not in recipe:
            raise RecipeError(f"missing key {key!r}")
    return recipe


def check_keys(mapping, known: set, where: str) -> None:
    if not isinstance(mapping, dict):
        raise RecipeError(f"{where}: expected a mapping, got {type(mapping).__name__}")
    unknown = sorted(str(key) for key in mapping if key not in known)
    if unknown:
        raise RecipeError(f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(known))})")


def mapping(value, where: str) -> dict:
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise RecipeError(f"{where}: expected a mapping, got {type(value).__name__}")
    return value


def string_list(value, where: str) -> list[str]:
    values = value if isinstance(value, list) else [value]
    if not values or not all(isinstance(v, str) and v for v in values):
        raise RecipeError(f"{where}: expected a name or a list of names")
    return values


# -- recipe options as dbicp arguments ----------------------------------------------------

@functools.cache
def command_parser(command: str) -> argparse.ArgumentParser:
    """dbicp's own parser of `command` (the options and values it accepts)."""
    return cli.build_parser().get_default("subcommand_parsers")[command]


def arguments(command: str, options: dict, where: str) -> list[str]:
    """The dbicp `command` arguments of a recipe's options."""
    actions = {s: a for a in command_parser(command)._actions for s in a.option_strings}
    argv = []
    for key, value in options.items():
        action = actions.get(f"--{key}")
        if action is None or key in OWN_OPTIONS[command]:
            reason = "set by this script" if action is not None else f"not an option of dbicp {command}"
            raise RecipeError(f"{where}: unknown key {key!r} ({reason})")
        flag = f"--{key}"
        if value is None:
            continue
        if action.nargs == 0:  # a bare flag
            if not isinstance(value, bool):
                raise RecipeError(f"{where}: {key!r} is a flag: give true or false")
            argv += [flag] if value else []
            continue
        if isinstance(value, (bool, dict)) or (isinstance(value, list) and not value):
            raise RecipeError(f"{where}: {key!r} needs a value or a list of values")
        values = [str(v) for v in value] if isinstance(value, list) else [str(value)]
        if isinstance(action, argparse._AppendAction):
            for item in values:
                argv += [flag, item]
        elif len(values) > 1 and action.nargs is None:
            raise RecipeError(f"{where}: {key!r} takes one value, got {len(values)}")
        else:
            argv += [flag, *values]
    return argv


def check_parses(argv: list[str], where: str) -> None:
    """Raise RecipeError with dbicp's own message when its parser rejects `argv`."""
    parser = command_parser(argv[0])
    messages = io.StringIO()
    try:
        with contextlib.redirect_stderr(messages):
            parser.parse_args(argv[1:])
    except SystemExit:
        lines = messages.getvalue().strip().splitlines()
        raise RecipeError(f"{where}: {lines[-1] if lines else 'dbicp ' + argv[0] + ' rejects the options'}") from None


# -- the plan -------------------------------------------------------------------------------

class DataSets:
    """The recipe's data sets, {GROUP/SET: (options, folder)} in recipe order, and the
    dataset steps of those the plan needs, each added before the first step that reads it."""

    def __init__(self, recipe: dict, work: Path, steps: list):
        self.sets, self.steps, self.added = {}, steps, set()
        for group, spec in mapping(recipe["datasets"], "datasets").items():
            where = f"datasets.{group}"
            check_keys(spec, {"options", "sets"}, where)
            if "sets" not in spec:
                raise RecipeError(f"{where}: missing key 'sets'")
            common = mapping(spec.get("options"), f"{where}.options")
            for name, options in mapping(spec["sets"], f"{where}.sets").items():
                full = f"{group}/{name}"
                if not NAME.fullmatch(full) or ".." in full.split("/"):
                    raise RecipeError(f"{where}.sets: {full!r} is not a data set name (letters, digits, _ . - /)")
                merged = {**common, **mapping(options, f"{where}.sets.{name}")}
                if merged.get("seed") is None:
                    raise RecipeError(f"{where}.sets.{name}: missing key 'seed'")
                self.sets[full] = (merged, work / "data" / full)
        if not self.sets:
            raise RecipeError("datasets: no data sets")

    def names(self, value, where: str) -> list[str]:
        """The set names of a name or list of names and shell patterns (matches sorted)."""
        resolved = []
        for name in string_list(value, where):
            if any(c in name for c in "*?["):
                matches = sorted(fnmatch.filter(self.sets, name))
                if not matches:
                    raise RecipeError(f"{where}: pattern {name!r} matches no data set")
                resolved += matches
            elif name in self.sets:
                resolved.append(name)
            else:
                raise RecipeError(f"{where}: no data set {name!r} in datasets")
        return resolved

    def need(self, value, where: str, optional: bool = False) -> list[str]:
        """The folders of the named sets, adding the steps that build them. optional: the
        build is skipped when a source of the set is not there (evaluations only)."""
        folders = []
        for name in self.names(value, where):
            options, folder = self.sets[name]
            if name not in self.added:
                self.added.add(name)
                argv = ["dataset", "--output", str(folder), *arguments("dataset", options, f"datasets: {name}")]
                self.steps.append(Step("dataset", name, argv, folder=folder, options=options,
                                       sources=sources(options) if optional else []))
            folders.append(str(folder))
        return folders


def plain_name(value, where: str) -> str:
    if not isinstance(value, str) or not NAME.fullmatch(value) or "/" in value:
        raise RecipeError(f"{where}: name must be a plain name (letters, digits, _ . -)")
    return value


def entry(value, required: tuple, where: str) -> dict:
    if not isinstance(value, dict):
        raise RecipeError(f"{where}: expected a mapping")
    for key in required:
        if key not in value:
            raise RecipeError(f"{where}: missing key {key!r}")
    return value


def plan_stages(stages, defaults: dict, data: DataSets, work: Path, max_minutes) -> dict:
    """Add the training steps; returns {stage name: run folder}."""
    if not isinstance(stages, list) or not stages:
        raise RecipeError("stages: a list of at least one training stage")
    run_dirs = {}
    for index, stage in enumerate(stages):
        entry(stage, ("name", "data", "val"), f"stages[{index}]")
        name = plain_name(stage["name"], f"stages[{index}]")
        where = f"stages[{index}] ({name})"
        if name in run_dirs:
            raise RecipeError(f"{where}: a second stage named {name!r}")
        options = {**mapping(defaults.get("train"), "defaults.train"),
                   **{k: v for k, v in stage.items() if k not in STAGE_KEYS}}
        for key in REQUIRED_STAGE_OPTIONS:
            if options.get(key) is None:
                raise RecipeError(f"{where}: missing key {key!r}")
        if not isinstance(stage["val"], str):
            raise RecipeError(f"{where}.val: one data set name")
        folders = data.need(stage["data"], f"{where}.data")
        val = data.need(stage["val"], f"{where}.val")[0]
        argv = ["train", *[a for folder in folders for a in ("--data", folder)], "--val", val]
        parent = stage.get("parent", stages[index - 1]["name"] if index else "scratch")
        if not isinstance(parent, str):
            raise RecipeError(f"{where}.parent: scratch, an earlier stage's name or a .pt file")
        if parent in run_dirs:
            argv += ["--init-from", str(run_dirs[parent] / "best.pt")]
        elif parent.endswith(".pt"):
            if not (REPO / parent).is_file():
                raise RecipeError(f"{where}.parent: model file {parent} not found")
            argv += ["--init-from", parent]
        elif parent != "scratch":
            raise RecipeError(f"{where}.parent: {parent!r} is neither scratch, an earlier stage nor a .pt file")
        run_dirs[name] = work / "runs" / name
        argv += ["--out", str(run_dirs[name]), "--resume", *arguments("train", options, where)]
        if max_minutes is not None:
            argv += ["--max-minutes", str(max_minutes)]
        data.steps.append(Step("train", name, argv, icp=mapping(stage.get("icp"), f"{where}.icp"),
                               folders=[Path(f) for f in [*folders, val]]))
    return run_dirs


def plan(recipe: dict, recipe_path: Path, work: Path, out: Path, max_minutes: float | None) -> list[Step]:
    """Every command of the recipe in run order; RecipeError naming the key of a problem."""
    name = plain_name(recipe["name"], "name")
    defaults = mapping(recipe.get("defaults"), "defaults")
    check_keys(defaults, {"train", "evaluate"}, "defaults")
    steps = []
    data = DataSets(recipe, work, steps)
    run_dirs = plan_stages(recipe["stages"], defaults, data, work, max_minutes)

    export = entry(recipe["export"], ("calibrate-on",), "export")
    checkpoint = run_dirs[recipe["stages"][-1]["name"]] / "best.pt"
    note = f"recipe {name} ({display_path(recipe_path)}, sha256 {file_sha256(recipe_path)})"
    argv = ["export", "--checkpoint", str(checkpoint), "--out", str(out), "--note", note,
            "--calibrate-on", *data.need(export["calibrate-on"], "export.calibrate-on"),
            *arguments("export", {k: v for k, v in export.items() if k != "calibrate-on"}, "export")]
    steps.append(Step("export", name, argv, checkpoint=checkpoint, out=out, note=note))

    evaluations = recipe.get("evaluate") or []
    if not isinstance(evaluations, list):
        raise RecipeError("evaluate: a list of evaluations")
    names = set()
    for index, evaluation in enumerate(evaluations):
        entry(evaluation, ("name", "data"), f"evaluate[{index}]")
        eval_name = plain_name(evaluation["name"], f"evaluate[{index}]")
        where = f"evaluate[{index}] ({eval_name})"
        if eval_name in names:
            raise RecipeError(f"{where}: a second evaluation named {eval_name!r}")
        names.add(eval_name)
        if not isinstance(evaluation["data"], str):
            raise RecipeError(f"{where}.data: one data set name")
        folder = data.need(evaluation["data"], f"{where}.data", optional=True)[0]
        options = {**mapping(defaults.get("evaluate"), "defaults.evaluate"),
                   **{k: v for k, v in evaluation.items() if k not in ("name", "data")}}
        json_path = work / "eval" / f"{eval_name}.json"
        argv = ["evaluate", "--data", folder, "--model", str(out), "--json", str(json_path),
                *arguments("evaluate", options, where)]
        set_options = data.sets[data.names(evaluation["data"], where)[0]][0]
        steps.append(Step("evaluate", eval_name, argv, stdout=json_path.with_suffix(".txt"), json=json_path,
                          model=out, sources=sources(set_options)))

    for step in steps:
        check_parses(step.argv, f"{step.kind} {step.name}")
    return steps


def sources(options: dict) -> list[str]:
    """The --source paths of a data set's options."""
    value = options.get("source") or []
    return [str(v) for v in value] if isinstance(value, list) else [str(value)]


def display_path(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(REPO))
    except ValueError:
        return str(path)


def file_sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# -- running it ------------------------------------------------------------------------------

class Log:
    """Prints each line; appends it to WORK/reproduce.log unless this is a dry run."""

    def __init__(self, work: Path, dry_run: bool):
        self.path = None if dry_run else work / "reproduce.log"

    def __call__(self, line: str) -> None:
        print(line, flush=True)
        if self.path is not None:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            stamp = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")
            with self.path.open("a") as log:
                log.write(f"{stamp} {line}\n")


def newer(path: Path, than: Path) -> bool:
    return path.is_file() and than.is_file() and path.stat().st_mtime >= than.stat().st_mtime


def done(step: Step) -> str | None:
    """Why `step` need not run (its output is there and current), or None."""
    if step.kind == "dataset":
        marker = step.extra["folder"] / BUILT_MARKER
        if marker.is_file() and (step.extra["folder"] / "manifest.json").is_file():
            if json.loads(marker.read_text()) != step.extra["options"]:
                raise RecipeError(f"datasets: {step.name}: {step.extra['folder']} was built with other "
                                  "options; remove it to build it again")
            return f"data set {step.name} is built"
    if step.kind == "export":
        out = step.extra["out"]
        metadata = out.with_suffix(".json")
        if (newer(out, step.extra["checkpoint"]) and metadata.is_file()
                and json.loads(metadata.read_text()).get("notes", {}).get("text") == step.extra["note"]):
            return f"{out} is exported from the current checkpoint"
    if step.kind == "evaluate" and newer(step.extra["json"], step.extra["model"]):
        return f"evaluation {step.name} is newer than the model"
    return None


def check_icp(step: Step) -> None:
    """The stage's `icp` settings against those its data sets were built with."""
    for folder in step.extra["folders"]:
        built = json.loads((folder / "manifest.json").read_text())["settings"]["icp_config"]
        for key, value in step.extra["icp"].items():
            if key not in built or built[key] != value:
                raise RecipeError(f"stages ({step.name}).icp: {key} is {value!r} in the recipe, "
                                  f"{built.get(key)!r} in data set {folder}")


def execute(steps: list[Step], log: Log, dry_run: bool) -> int:
    for step in steps:
        absent = next((s for s in step.extra.get("sources", []) if not (REPO / s).exists()), None)
        if absent:
            log(f"# skip {step.kind} {step.name}: its source {absent} is not there")
            continue
        reason = done(step)
        if reason:
            log(f"# skip: {reason}")
            continue
        if step.kind == "train" and not dry_run:
            check_icp(step)
        log(f"+ {step.display()}")
        if dry_run:
            continue
        if step.stdout is not None:
            step.stdout.parent.mkdir(parents=True, exist_ok=True)
            with step.stdout.open("w") as stdout:
                code = subprocess.run([*DBICP, *step.argv], cwd=REPO, stdout=stdout, check=False).returncode
        else:
            code = subprocess.run([*DBICP, *step.argv], cwd=REPO, check=False).returncode
        if step.kind == "train" and code == EXIT_STOPPED:
            log(f"# stage {step.name} stopped at --max-minutes; run the same command again to continue")
            return EXIT_STOPPED
        if code != 0:
            log(f"# dbicp {step.kind} ({step.name}) failed with exit code {code}")
            return code
        if step.kind == "dataset":
            (step.extra["folder"] / BUILT_MARKER).write_text(json.dumps(step.extra["options"], indent=1))
    log("# done" if not dry_run else "# dry run: nothing was run")
    return 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("recipe", type=Path, help="recipe YAML (scripts/recipes/NAME.yaml)")
    parser.add_argument("--work", type=Path, required=True,
                        help="folder for the data sets (data/), runs (runs/), evaluations (eval/) and the log")
    parser.add_argument("--out", type=Path, default=None, help="model file to write (default: WORK/NAME.pt)")
    parser.add_argument("--max-minutes", type=float, default=None,
                        help="stop a training stage after a checkpoint once M minutes have passed (exit 3)")
    parser.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    args = parser.parse_args(argv)
    work = args.work.resolve()
    prog = Path(__file__).name
    try:
        recipe = load_recipe(args.recipe)
        out = (args.out or work / f"{recipe['name']}.pt").resolve()
        if out.suffix != ".pt":
            raise RecipeError(f"--out {args.out}: a .pt file")
        steps = plan(recipe, args.recipe, work, out, args.max_minutes)
        log = Log(work, args.dry_run)
        log(f"# recipe {recipe['name']} ({display_path(args.recipe)}): {len(steps)} commands, work folder {work}")
        return execute(steps, log, args.dry_run)
    except RecipeError as error:
        print(f"{prog}: error: {args.recipe}: {error}", file=sys.stderr)
        return EXIT_BAD_RECIPE
    except KeyboardInterrupt:
        print(f"{prog}: interrupted; run the same command again to continue", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())

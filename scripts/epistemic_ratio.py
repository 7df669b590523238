"""The epistemic ratio between two `dbicp evaluate --json` results of the same model: the
mean epistemic trace on data the model never saw (sensors or environments left out of its
training) over the mean on in-distribution data, for translation and rotation (issue 10's
target: at least 3). Prints JSON.

    .venv/bin/python scripts/epistemic_ratio.py OOD.json IN_DISTRIBUTION.json
"""
from __future__ import annotations

import argparse
import json
import sys

from dbicp_ros.evaluation.report import epistemic_ratio


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("ood", help="dbicp evaluate --json of the left-out data")
    parser.add_argument("reference", help="dbicp evaluate --json of in-distribution data, same model")
    args = parser.parse_args(argv)
    results = {name: json.load(open(path)) for name, path in (("ood", args.ood), ("reference", args.reference))}
    models = {name: result.get("model") for name, result in results.items()}
    if any(model is None for model in models.values()):
        print("both results need a model (dbicp evaluate --model)", file=sys.stderr)
        return 2
    if models["ood"].get("sha256") != models["reference"].get("sha256"):
        print("the two results come from different models", file=sys.stderr)
        return 2
    parts = {name: model["covariance_parts"]["all"] for name, model in models.items()}
    ratio = epistemic_ratio(parts, "ood")
    print(json.dumps({"model": models["ood"].get("path"), "sha256": models["ood"].get("sha256"),
                      "ood": args.ood, "reference": args.reference,
                      "translation": ratio["translation"], "rotation": ratio["rotation"],
                      "ood_traces": parts["ood"], "reference_traces": parts["reference"]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())

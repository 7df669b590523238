"""`dbicp fuse` on a small replay folder: the outputs and their schema, nothing written
outside --out; and bad input (no pairs.npz, no ground truth, a method without covariances,
bad options): a one-line error, exit code 2, no traceback."""
from __future__ import annotations

import json

import numpy as np
import pytest

from dbicp_ros.cli import main as dbicp
from dbicp_ros.commands.exit_codes import EXIT_OK, EXIT_USAGE

import fusion_synthetic

pytest.importorskip("gtsam")

ROW_KEYS = {"ate_m", "ate_outage_m", "nees", "nees_outage", "cover95", "cover95_outage", "final_error_m",
            "max_error_m", "n", "n_outage"}


@pytest.fixture(scope="module")
def chain():
    return fusion_synthetic.make_chain(50, seed=11)


def test_fuse_writes_the_report(chain, tmp_path, capsys):
    replay = fusion_synthetic.write_replay_folder(tmp_path / "replay", chain)
    before = {p for p in tmp_path.rglob("*")}
    out = tmp_path / "fusion"
    code = dbicp(["fuse", str(replay), "--out", str(out), "--fix-rate", "2", "--seed", "4", "--outage", "1s,3s",
                  "--no-progress"])
    assert code == EXIT_OK
    assert {p for p in tmp_path.rglob("*")} - before == {out} | set(out.rglob("*"))
    assert sorted(p.name for p in out.iterdir()) == ["fixes.csv", "fusion.json", "fusion.png", "report.md"]
    document = json.loads((out / "fusion.json").read_text())
    methods = ["model", "hessian", "constant", "constant-fit", "fixed"]
    assert [k for k in document if k != "meta"] == methods
    for method in methods:
        row = document[method]
        assert ROW_KEYS <= set(row) and ROW_KEYS <= set(row["isam2"])
        assert {"ate_m", "ate_outage_m"} <= set(row["isam2"]["final"])
        assert row["n"] == 50 and row["n_outage"] == 21
    meta = document["meta"]
    assert meta["fixes"] == {"std_m": 0.5, "rate_hz": 2.0, "seed": 4, "outages": ["1s,3s"],
                             "outage_intervals_s": [[1.0, 3.0]], "count": 5, "nodes_in_outage": 21}
    assert meta["gtsam_version"] and meta["fixed_variance"]["position_m2"] == 0.1
    # the true covariances are consistent, 10 x too small ones are not
    assert 0.3 < document["model"]["nees"] < 3.0 and document["hessian"]["nees"] > 3.0
    lines = (out / "fixes.csv").read_text().splitlines()
    assert lines[0].startswith("scan,stamp_s,x_m") and len(lines) == 6  # fixes at 0, 0.5, 3.5, 4, 4.5 s
    assert "| model |" in (out / "report.md").read_text() and "](fusion.png)" in (out / "report.md").read_text()
    assert (out / "fusion.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "| model |" in capsys.readouterr().out


def test_methods_option_and_the_fixed_variance(chain, tmp_path):
    replay = fusion_synthetic.write_replay_folder(tmp_path / "replay", chain)
    out = tmp_path / "fusion"
    code = dbicp(["fuse", str(replay), "--out", str(out), "--methods", "fixed,model", "--fixed-variance", "0.01,0.001",
                  "--outage", "none", "--no-plots", "--no-progress"])
    assert code == EXIT_OK
    document = json.loads((out / "fusion.json").read_text())
    assert [k for k in document if k != "meta"] == ["fixed", "model"]
    assert document["meta"]["fixed_variance"]["orientation_rad2"] == 0.001
    assert document["model"]["ate_outage_m"] is None and document["meta"]["fixes"]["outages"] == []
    assert not (out / "fusion.png").exists()


def run_bad(args, capsys) -> str:
    code = dbicp(["fuse", *map(str, args), "--no-progress"])
    captured = capsys.readouterr()
    assert code == EXIT_USAGE, captured.err
    assert "Traceback" not in captured.err + captured.out
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("dbicp fuse: error: ")
    return lines[0]


def test_bad_input_exits_2_with_one_line_and_no_traceback(chain, tmp_path, capsys):
    out = tmp_path / "out"
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no pairs.npz" in run_bad([empty, "--out", out], capsys)
    (empty / "metrics.json").write_text("{}")  # a replay with --init paper: no pairs.npz
    assert "--init paper" in run_bad([empty, "--out", out], capsys)
    assert "not a replay folder" in run_bad([tmp_path / "missing", "--out", out], capsys)
    no_truth = fusion_synthetic.write_replay_folder(tmp_path / "no_truth", chain, drop=("scan_T_world_sensor",))
    assert "no ground truth" in run_bad([no_truth, "--out", out], capsys)
    no_hessian = fusion_synthetic.write_replay_folder(tmp_path / "no_hessian", chain, drop=("cov_hessian",))
    message = run_bad([no_hessian, "--out", out], capsys)
    assert "no covariances of method 'hessian'" in message
    good = fusion_synthetic.write_replay_folder(tmp_path / "good", chain)
    assert "'censi'" in run_bad([good, "--out", out, "--methods", "model,censi"], capsys)
    assert "--outage" in run_bad([good, "--out", out, "--outage", "0.9,0.1"], capsys)
    assert "--fix-std" in run_bad([good, "--out", out, "--fix-std", "0"], capsys)
    assert "--fixed-variance" in run_bad([good, "--out", out, "--fixed-variance", "0.1"], capsys)
    (tmp_path / "corrupt").mkdir()
    (tmp_path / "corrupt" / "pairs.npz").write_bytes(b"not a zip file")
    assert "cannot read" in run_bad([tmp_path / "corrupt", "--out", out], capsys)
    nan_truth = fusion_synthetic.make_chain(50, seed=11)
    nan_truth.world[7, 0, 3] = np.nan
    assert "not finite" in run_bad([fusion_synthetic.write_replay_folder(tmp_path / "nan", nan_truth), "--out", out],
                                   capsys)
    assert not out.exists()


def test_fusion_modules_do_not_import_rclpy():
    import subprocess
    import sys

    code = ("import sys, dbicp_ros.fusion.run, dbicp_ros.fusion.report, dbicp_ros.commands.fuse; "
            "assert 'rclpy' not in sys.modules, 'rclpy imported'")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert result.returncode == 0, result.stderr

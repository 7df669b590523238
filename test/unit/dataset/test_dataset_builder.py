"""The ICP-error data set builder: stored errors against direct ICP runs, determinism,
resuming, split builds, the initial-guess strategies and the manifest."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from dbicp_ros import cli, se3
from dbicp_ros.covariance.analytic import censi_covariance, hessian_covariance
from dbicp_ros.dataset import (BuildSettings, ConstantVelocityGuess, PairMotion, PaperGuess,
                               SequenceSource, SimulatedSource, build_dataset, load_dataset,
                               make_strategy, merge_dataset, read_shard, strategy_from_dict)
from dbicp_ros.dataset.builder import pair_motion, shard_rng
from dbicp_ros.dataset.shards import SHARD_FIELDS, write_shard
from dbicp_ros.errors import InputError
from dbicp_ros.files import file_sha256
from dbicp_ros.readers import relative_motion
from dbicp_ros.readers.pose_files import write_kitti_poses
from dbicp_ros.odometry import constant_velocity_guess
from dbicp_ros.registration import ICPConfig, prepare_scan, register

from structured_scene import pose, scan_from_pose, structured_scene

K = 2
SIM_SOURCE = SimulatedSource(world="street", sensor="vlp16", num_scans=5, seed=3)


def small_settings(seed: int = 7, strategy=None, sources=(SIM_SOURCE,), pairs_per_shard: int = 2,
                   guesses: int = K, resample: str = "guess") -> BuildSettings:
    """4 pairs x K guesses in 2 shards of a short simulated street."""
    return BuildSettings(icp_config=ICPConfig(), strategy=strategy or make_strategy("mixture"),
                         sources=sources, guesses=guesses, pairs_per_shard=pairs_per_shard,
                         resample=resample, seed=seed)


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """A complete small build (folder, settings, report)."""
    folder = tmp_path_factory.mktemp("dataset") / "full"
    settings = small_settings()
    report = build_dataset(folder, settings, progress=False)
    return folder, settings, report


@pytest.fixture(scope="module")
def sim_sequence():
    return SIM_SOURCE.open()


def shard_contents(folder: Path) -> dict[str, dict[str, np.ndarray]]:
    return {path.name: read_shard(path) for path in sorted(folder.glob("shard-*.npz"))}


def assert_same_arrays(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for name in a:
        for field in SHARD_FIELDS:
            assert a[name][field].dtype == b[name][field].dtype, (name, field)
            assert np.array_equal(a[name][field], b[name][field]), (name, field)


# -- stored registrations against direct runs of the ICP chain -------------------------------

def test_stored_registrations_match_direct_icp(built, sim_sequence):
    folder, settings, _ = built
    dataset = load_dataset(folder, verify=True)
    config = settings.icp_config
    assert len(dataset) == 4 * K
    for position, entry in enumerate(dataset.shards):
        shard = dataset.shard_arrays(position)
        # The guesses: the shard's generator, per pair K guesses then the sampling seeds.
        rng = shard_rng(settings.seed, entry["index"])
        for pair in range(entry["first_pair"], entry["first_pair"] + entry["num_pairs"]):
            draw = settings.strategy.sample(pair_motion(sim_sequence, pair), K, rng)
            seeds = rng.integers(0, np.iinfo(np.uint64).max, size=K, dtype=np.uint64, endpoint=True)
            rows = np.flatnonzero(shard["pair_index"] == pair)
            assert list(shard["guess_index"][rows]) == list(range(K))
            np.testing.assert_array_equal(shard["T_init"][rows], draw.T_init)
            np.testing.assert_array_equal(shard["sampling_seed"][rows], seeds)
            assert tuple(shard["guess_strategy"][rows]) == draw.strategy
        for row in range(entry["num_registrations"]):
            pair = int(shard["pair_index"][row])
            T_gt = relative_motion(sim_sequence, pair, pair + 1)
            np.testing.assert_allclose(shard["T_gt"][row], T_gt, atol=1e-12)
            np.testing.assert_allclose(shard["xi"][row], se3.xi_error(shard["T_hat"][row], shard["T_gt"][row]),
                                       atol=1e-12)
            # T_hat again from the stored seed and guess, with the public ICP chain.
            sampling = np.random.default_rng(int(shard["sampling_seed"][row]))
            reference = prepare_scan(sim_sequence[pair].points, config, sampling)
            reading = prepare_scan(sim_sequence[pair + 1].points, config, sampling)
            result = register(reading, reference, shard["T_init"][row], config)
            np.testing.assert_allclose(shard["T_hat"][row], result.T_hat, atol=1e-10)
            np.testing.assert_array_equal(shard["reading_points"][row], result.reading_points.astype(np.float32))
            np.testing.assert_array_equal(shard["reference_points"][row],
                                          result.reference_points.astype(np.float32))
            assert shard["num_iterations"][row] == result.num_iterations
            assert shard["converged"][row] == result.converged
            np.testing.assert_allclose(shard["fitness"][row], result.fitness, rtol=1e-12)
            np.testing.assert_allclose(shard["inlier_rmse"][row], result.inlier_rmse, rtol=1e-12)
            np.testing.assert_allclose(shard["cov_hessian"][row], hessian_covariance(result), rtol=1e-9)
            np.testing.assert_allclose(shard["cov_censi"][row],
                                       censi_covariance(result, SIM_SOURCE.censi_noise_std), rtol=1e-9)
            assert shard["environment"][row] == "street"
            assert shard["stamp_reading"][row] == pytest.approx(sim_sequence.stamps[pair + 1])
    # A street pair from guesses of a few cm converges to about a centimetre.
    xi = dataset.arrays(["xi"])["xi"]
    assert np.median(np.linalg.norm(xi[:, :3], axis=1)) < 0.1


def test_pair_resampling_shares_one_sampling(tmp_path, sim_sequence):
    settings = small_settings(sources=(SIM_SOURCE.__class__(world="street", sensor="vlp16",
                                                            num_scans=2, seed=3),),
                              resample="pair")
    build_dataset(tmp_path, settings, progress=False)
    shard = load_dataset(tmp_path).arrays()
    assert shard["sampling_seed"][0] == shard["sampling_seed"][1]
    np.testing.assert_array_equal(shard["reading_points"][0], shard["reading_points"][1])
    assert not np.array_equal(shard["T_init"][0], shard["T_init"][1])


# -- determinism, resuming, split builds --------------------------------------------------------

def test_same_seed_gives_identical_shards(built, tmp_path):
    folder, settings, report = built
    again = build_dataset(tmp_path / "again", settings, progress=False)
    assert_same_arrays(shard_contents(folder), shard_contents(tmp_path / "again"))
    assert [e["sha256"] for e in again.manifest["shards"]] == [e["sha256"] for e in report.manifest["shards"]]


def test_resume_rebuilds_only_missing_or_corrupt_shards(built, tmp_path):
    folder, settings, report = built
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    original = shard_contents(folder)
    (copy / "shard-000001.npz").unlink()
    kept_mtime = (copy / "shard-000000.npz").stat().st_mtime_ns
    resumed = build_dataset(copy, settings, progress=False)
    assert resumed.built == [1] and resumed.reused == [0]
    assert (copy / "shard-000000.npz").stat().st_mtime_ns == kept_mtime
    assert_same_arrays(original, shard_contents(copy))
    # A shard whose bytes no longer match the manifest's checksum is rebuilt too.
    (copy / "shard-000000.npz").write_bytes(b"not a shard")
    assert build_dataset(copy, settings, progress=False).built == [0]
    assert_same_arrays(original, shard_contents(copy))
    assert not list(copy.glob(".*tmp*"))


def test_resume_refuses_other_settings(built, tmp_path):
    folder, settings, _ = built
    copy = tmp_path / "copy"
    shutil.copytree(folder, copy)
    with pytest.raises(ValueError, match="other settings"):
        build_dataset(copy, small_settings(seed=settings.seed + 1), progress=False)


def test_shard_jobs_partition_the_plan_and_merge(built, tmp_path):
    folder, settings, _ = built
    settings = small_settings(pairs_per_shard=1)  # 4 shards over 3 jobs
    split = tmp_path / "split"
    reports = [build_dataset(split, settings, job=(i, 3), progress=False) for i in range(3)]
    indices = [sorted(e["index"] for e in r.manifest["shards"]) for r in reports]
    assert indices == [[0, 3], [1], [2]]
    assert sorted(sum(indices, [])) == list(range(reports[0].manifest["plan"]["num_shards"]))
    assert not (split / "manifest.json").exists()
    with pytest.raises(ValueError, match="planned shards are in no part"):
        merge_dataset(split, [split / "manifest-0-of-3.json", split / "manifest-1-of-3.json"])
    merged = merge_dataset(split)
    assert [e["index"] for e in merged["shards"]] == [0, 1, 2, 3]
    whole = build_dataset(tmp_path / "whole", settings, progress=False)
    assert merged["shards"] == whole.manifest["shards"]
    assert_same_arrays(shard_contents(split), shard_contents(tmp_path / "whole"))
    assert len(load_dataset(split, verify=True)) == 4 * K


# -- initial-guess strategies ---------------------------------------------------------------

def test_paper_guesses_are_proportional_to_the_motion():
    """log(T^-1 T_init): mean 0 and std sqrt(a^2 + b^2) s over pairs, std b s within a pair
    around a per-pair bias of std a s, s = max(|log T|, floor)."""
    strategy = PaperGuess()
    xi_motion = np.array([1.2, -0.03, 0.0, 0.0, 0.002, 0.04])  # forward, yaw, a zero component
    rng = np.random.default_rng(0)
    pairs, guesses = 3000, 4
    for factor in (1.0, 2.0):
        T = se3.exp(factor * xi_motion)
        s = strategy.scale(T)
        np.testing.assert_allclose(s, np.maximum(np.abs(factor * xi_motion), [0.05] * 3 + [0.005] * 3))
        delta = np.stack([se3.log(se3.inverse(T) @ strategy.sample(PairMotion(T_gt=T), guesses, rng).T_init)
                          for _ in range(pairs)])  # (pairs, guesses, 6)
        overall = delta.reshape(-1, 6)
        np.testing.assert_allclose(overall.std(0) / s, np.hypot(0.25, 0.2), rtol=0.05)
        assert np.all(np.abs(overall.mean(0) / s) < 4 * np.hypot(0.25, 0.2) / np.sqrt(pairs))
        within = delta.std(axis=1, ddof=1)
        np.testing.assert_allclose(np.sqrt((within ** 2).mean(0)) / s, 0.2, rtol=0.05)
        bias = delta.mean(axis=1)
        np.testing.assert_allclose(bias.std(0) / s, np.sqrt(0.25 ** 2 + 0.2 ** 2 / guesses), rtol=0.06)
    assert strategy.to_dict() == {"name": "paper", "a": 0.25, "b": 0.2, "floor_rho": 0.05, "floor_phi": 0.005}


def test_constant_velocity_guesses_follow_the_node_prior():
    strategy = ConstantVelocityGuess()
    T_prev = se3.exp(np.array([0.9, 0.01, 0.0, 0.0, 0.0, 0.02]))
    T_gt = se3.exp(np.array([1.0, 0.0, 0.01, 0.001, 0.0, 0.03]))
    motion = PairMotion(T_gt=T_gt, T_prev=T_prev, dt=0.12, dt_prev=0.1)
    prior = constant_velocity_guess(T_prev, 0.1, 0.12)
    np.testing.assert_allclose(strategy.prior(motion), prior)
    rng = np.random.default_rng(1)
    delta = se3.log(se3.inverse(prior) @ strategy.sample(motion, 20000, rng).T_init)
    lever = 0.5 * (0.1 + 0.12) * 0.12
    expected = np.sqrt((np.array([1.0, 0.5, 0.5, 0.5, 0.5, 0.5]) * lever) ** 2
                       + np.array([0.02, 0.01, 0.01, 0.002, 0.001, 0.001]) ** 2)
    np.testing.assert_allclose(delta.std(0), expected, rtol=0.05)
    assert np.all(np.abs(delta.mean(0)) < 4 * expected / np.sqrt(20000))
    first = strategy.sample(PairMotion(T_gt=T_gt, dt=0.1), 3, rng).T_init
    assert np.all(np.linalg.norm(se3.log(first)[:, :3], axis=1) < 0.2)  # around identity


def test_mixture_draws_both_and_round_trips():
    strategy = make_strategy("mixture", paper_fraction=0.3, paper={"a": 0.5})
    assert strategy.paper.a == 0.5
    assert strategy_from_dict(json.loads(json.dumps(strategy.to_dict()))) == strategy
    T = se3.exp(np.array([1.0, 0, 0, 0, 0, 0.02]))
    motion = PairMotion(T_gt=T, T_prev=T, dt=0.1, dt_prev=0.1)
    labels = strategy.sample(motion, 4000, np.random.default_rng(2)).strategy
    assert labels.count("paper") / 4000 == pytest.approx(0.3, abs=0.03)
    assert set(labels) == {"paper", "constant-velocity"}
    with pytest.raises(ValueError, match="unknown initial-guess strategy"):
        make_strategy("oracle")
    with pytest.raises(ValueError, match="paper_fraction"):
        make_strategy("mixture", paper_fraction=1.5)
    with pytest.raises(ValueError, match="bad parameters"):
        make_strategy("paper", c=1.0)


def test_mixture_without_wide_guesses_draws_what_it_drew_before():
    T = se3.exp(np.array([1.0, 0.1, 0, 0, 0, 0.02]))
    motion = PairMotion(T_gt=T, T_prev=T, dt=0.1, dt_prev=0.1)
    mixture = make_strategy("mixture", paper_fraction=0.3)
    assert "wide" not in mixture.to_dict()
    draw = mixture.sample(motion, 50, np.random.default_rng(7))
    rng = np.random.default_rng(7)
    use_paper = rng.random(50) < 0.3
    paper, prior = mixture.paper.sample(motion, 50, rng), mixture.constant_velocity.sample(motion, 50, rng)
    np.testing.assert_array_equal(draw.T_init, np.where(use_paper[:, None, None], paper.T_init, prior.T_init))


def test_wide_guesses_give_the_heavy_tail():
    T = se3.exp(np.array([0.1, 0.0, 0, 0, 0, 0.0]))  # a slow motion: small paper guesses
    motion = PairMotion(T_gt=T, T_prev=T, dt=0.1, dt_prev=0.1)
    strategy = make_strategy("mixture", paper_fraction=0.25, wide_fraction=0.1)
    assert strategy_from_dict(json.loads(json.dumps(strategy.to_dict()))) == strategy
    draw = strategy.sample(motion, 6000, np.random.default_rng(3))
    labels = np.array(draw.strategy)
    assert np.mean(labels == "wide") == pytest.approx(0.1, abs=0.015)
    assert np.mean(labels == "paper") == pytest.approx(0.25, abs=0.02)
    error = np.array([se3.log(np.linalg.solve(T, T_init)) for T_init in draw.T_init])
    wide_x = np.abs(error[labels == "wide", 0])
    other_x = np.abs(error[labels != "wide", 0])
    assert np.percentile(wide_x, 90) > 0.3 and np.percentile(other_x, 99) < 0.3
    assert np.percentile(wide_x, 10) < 0.05  # log-uniform scale: small ones too
    with pytest.raises(ValueError, match="must not exceed 1"):
        make_strategy("mixture", paper_fraction=0.95, wide_fraction=0.1)
    with pytest.raises(ValueError, match="min_fraction"):
        make_strategy("wide", min_fraction=0.0)


def test_simulated_source_with_rate_and_randomised_noise_round_trips():
    from dbicp_ros.dataset.sources import source_from_dict

    source = SimulatedSource(world="corridor", sensor="hesai_xt32", num_scans=3, seed=5, rate_hz=20.0,
                             randomise_noise=True)
    assert source_from_dict(json.loads(json.dumps(source.to_dict()))) == source
    assert source.censi_noise_std == pytest.approx(source.sensor_model().range_noise_std)
    assert source.censi_noise_std != SimulatedSource(world="corridor", sensor="hesai_xt32").censi_noise_std
    sequence = source.open()
    assert sequence.sensor.sweep_period == pytest.approx(0.05) and sequence.sensor.azimuth_steps == 1000
    assert np.diff(sequence.stamps) == pytest.approx(0.05)
    assert "20hz-randomised" in source.name
    old = {key: value for key, value in source.to_dict().items() if key not in ("rate_hz", "randomise_noise")}
    assert source_from_dict(old).rate_hz == 10.0  # manifests written before these fields


def test_simulated_source_with_a_randomised_layout_round_trips():
    from dbicp_ros.dataset.sources import source_from_dict

    source = SimulatedSource(world="corridor", sensor="os2_64", num_scans=3, seed=6, randomise_layout=True)
    assert source_from_dict(json.loads(json.dumps(source.to_dict()))) == source
    assert source.sensor_model().elevations_deg != SimulatedSource(world="corridor", sensor="os2_64",
                                                                   seed=6).sensor_model().elevations_deg
    assert source.open().sensor == source.sensor_model()  # the sequence scans with the drawn layout
    assert source.name.endswith("-layout-seed6")
    old = {key: value for key, value in source.to_dict().items() if key != "randomise_layout"}
    assert source_from_dict(old).randomise_layout is False  # manifests written before the field


def test_a_pair_stride_registers_scan_i_plus_s_to_scan_i(tmp_path, sim_sequence):
    from dataclasses import replace

    from dbicp_ros.evaluation.report import trajectory_chains

    settings = replace(small_settings(), pair_stride=2)
    build_dataset(tmp_path / "stride", settings, progress=False)
    dataset = load_dataset(tmp_path / "stride")
    assert dataset.pair_stride == 2 and BuildSettings.from_dict(dataset.settings) == settings
    arrays = dataset.arrays(["T_gt", "T_init", "pair_index", "guess_index", "source_index",
                             "stamp_reference", "stamp_reading"])
    assert sorted(set(arrays["pair_index"].tolist())) == [0, 1, 2]  # 5 scans: (0, 2), (1, 3), (2, 4)
    for k, pair in enumerate(arrays["pair_index"]):
        np.testing.assert_allclose(arrays["T_gt"][k], relative_motion(sim_sequence, int(pair), int(pair) + 2),
                                   atol=1e-12)
        assert arrays["stamp_reading"][k] == pytest.approx(sim_sequence.stamps[int(pair) + 2])
    # the prior of pair 2 is the motion of (0, 2): its constant-velocity guess extrapolates it
    motion = pair_motion(sim_sequence, 2, 2)
    np.testing.assert_allclose(motion.T_prev, relative_motion(sim_sequence, 0, 2), atol=1e-12)
    assert motion.dt == pytest.approx(sim_sequence.stamps[4] - sim_sequence.stamps[2])
    assert "pair_stride" not in small_settings().to_dict()  # stride 1: the manifests of before
    # trajectories chain the pairs that meet: (0, 2) then (2, 4); (1, 3) alone is no chain
    chains = trajectory_chains(arrays["source_index"], arrays["pair_index"], arrays["guess_index"], 0, stride=2)
    assert [arrays["pair_index"][rows].tolist() for rows in chains] == [[0, 2]]
    with pytest.raises(InputError, match="fewer than 6 scans"):
        build_dataset(tmp_path / "too_far", replace(small_settings(), pair_stride=5), progress=False)


# -- manifest, format, loader ------------------------------------------------------------------

def test_manifest_describes_the_build(built):
    folder, settings, report = built
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["format"] == "dbicp-icp-error-dataset"
    assert manifest["package_version"] and manifest["created"]
    assert manifest["settings"]["icp_config"] == ICPConfig().to_dict()
    assert manifest["settings"]["strategy"] == settings.strategy.to_dict()
    assert manifest["settings"]["seed"] == 7 and manifest["settings"]["guesses"] == K
    assert "SeedSequence" in manifest["settings"]["seed_derivation"]
    assert manifest["settings"]["sources"] == [{
        "kind": "sim", "world": "street", "sensor": "vlp16", "num_scans": 5, "seed": 3,
        "speed_range": [0.0, 15.0], "motion_distortion": True, "environment": "street",
        "censi_noise_std": 0.03}]
    assert manifest["plan"]["num_shards"] == 2 and manifest["plan"]["num_registrations"] == 4 * K
    for entry in manifest["shards"]:
        assert entry["sha256"] == file_sha256(folder / entry["file"])
        assert entry["num_registrations"] == len(read_shard(folder / entry["file"], ["xi"])["xi"])
    dataset = load_dataset(folder)
    assert dataset.icp_config == ICPConfig() and dataset.strategy == settings.strategy
    assert dataset[5]["pair_index"] == 2 and dataset[5]["guess_index"] == 1
    with np.load(folder / "shard-000000.npz", allow_pickle=False) as raw:  # numpy alone reads it
        assert set(raw.files) == set(SHARD_FIELDS)
        assert raw["reading_points"].shape == (K * 2, 2048, 3)
        assert raw["reading_points"].dtype == np.float32


def test_bad_shards_and_partial_manifests_are_refused(built, tmp_path):
    folder, _, _ = built
    arrays = read_shard(folder / "shard-000000.npz")
    with pytest.raises(ValueError, match="missing fields"):
        write_shard(tmp_path / "bad.npz", {k: v for k, v in arrays.items() if k != "xi"})
    with pytest.raises(ValueError, match="holds 3 registrations"):
        write_shard(tmp_path / "bad.npz", {**arrays, "xi": arrays["xi"][:3]})
    (tmp_path / "junk.npz").write_bytes(b"junk")
    with pytest.raises(ValueError, match="not a readable"):
        read_shard(tmp_path / "junk.npz")
    manifest = json.loads((folder / "manifest.json").read_text())
    manifest["shards"] = manifest["shards"][:1]
    (tmp_path / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ValueError, match="1 of 2 planned shards"):
        load_dataset(tmp_path)
    assert len(load_dataset(tmp_path, allow_partial=True).shards) == 1
    with pytest.raises(ValueError, match="num_scans"):
        SimulatedSource(world="street", num_scans=1)
    with pytest.raises(ValueError, match="unknown simulated world"):
        SimulatedSource(world="moon")


# -- command line, recorded sources, parallel workers --------------------------------------------

def write_yard_kitti(folder: Path, num_scans: int = 3, num_points: int = 30000) -> None:
    """A KITTI sequence of the structured test yard (Tr = identity, 10 Hz, 0.8 m steps)."""
    scene = structured_scene()
    rng = np.random.default_rng(5)
    (folder / "velodyne").mkdir(parents=True)
    poses = np.stack([pose(x=0.8 * i, y=0.05 * i, z=1.7, yaw=0.02 * i) for i in range(num_scans)])
    for i, T in enumerate(poses):
        points = scan_from_pose(scene, T, num_points, 0.01, rng)
        xyzi = np.column_stack([points, np.zeros(len(points))]).astype("<f4")
        xyzi.tofile(folder / "velodyne" / f"{i:06d}.bin")
    write_kitti_poses(folder / "poses.txt", poses)
    (folder / "calib.txt").write_text("Tr: 1 0 0 0 0 1 0 0 0 0 1 0\n")
    (folder / "times.txt").write_text("".join(f"{0.1 * i:.6e}\n" for i in range(num_scans)))


def test_cli_builds_a_recorded_sequence_in_parallel(tmp_path, capsys):
    write_yard_kitti(tmp_path / "yard")
    out = tmp_path / "cli"
    code = cli.main(["dataset", "--output", str(out), "--source", str(tmp_path / "yard"),
                     "--environment", "yard", "--strategy", "paper", "--guesses", "1",
                     "--shard-size", "1", "--workers", "2", "--seed", "4", "--no-progress"])
    assert code == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["registrations"] == 2 and summary["built_now"] == 2
    dataset = load_dataset(out, verify=True)
    assert dataset.sources[0]["kind"] == "sequence" and dataset.sources[0]["environment"] == "yard"
    arrays = dataset.arrays(["environment", "xi", "T_gt"])
    assert list(arrays["environment"]) == ["yard", "yard"]
    assert np.all(np.linalg.norm(arrays["xi"][:, :3], axis=1) < 0.05)  # a well constrained yard
    # The two worker processes built what one in-process build builds.
    settings = BuildSettings(icp_config=ICPConfig(), strategy=make_strategy("paper"),
                             sources=(SequenceSource(str(tmp_path / "yard"), environment="yard"),),
                             guesses=1, pairs_per_shard=1, seed=4)
    build_dataset(tmp_path / "serial", settings, progress=False)
    assert_same_arrays(shard_contents(out), shard_contents(tmp_path / "serial"))
    assert cli.main(["dataset", "--output", str(tmp_path / "x"), "--shard", "3/3",
                     "--sim-world", "street"]) == 2
    assert "need 0 <= i < n" in capsys.readouterr().err


def test_scans_too_small_for_the_network_are_skipped_and_listed(tmp_path):
    write_yard_kitti(tmp_path / "sparse", num_scans=2, num_points=1500)
    settings = BuildSettings(icp_config=ICPConfig(), strategy=make_strategy("constant-velocity"),
                             sources=(SequenceSource(str(tmp_path / "sparse")),), guesses=2)
    report = build_dataset(tmp_path / "out", settings, progress=False)
    (entry,) = report.manifest["shards"]
    assert entry["num_registrations"] == 0 and len(entry["skipped"]) == 2
    assert "num_samples = 2048" in entry["skipped"][0]["reason"]
    dataset = load_dataset(tmp_path / "out", verify=True)
    assert len(dataset) == 0 and dataset.arrays(["xi"])["xi"].shape == (0, 6)


def test_simulated_source_is_the_sequence_dbicp_sim_writes(tmp_path, capsys):
    assert cli.main(["sim", "--world", "street", "--sensor", "vlp16", "--scans", "2", "--seed", "3",
                     "--out", str(tmp_path / "sim"), "--format", "kitti"]) == 0
    capsys.readouterr()
    on_the_fly = SimulatedSource(world="street", sensor="vlp16", num_scans=2, seed=3).open()
    written = SequenceSource(str(tmp_path / "sim" / "kitti")).open()
    for i in range(2):
        np.testing.assert_allclose(on_the_fly[i].points, written[i].points, atol=1e-5)  # float32 file
    np.testing.assert_allclose(relative_motion(on_the_fly, 0, 1), relative_motion(written, 0, 1), atol=1e-9)


def test_a_bag_written_by_dbicp_sim_needs_no_source_options(tmp_path, capsys):
    """`dbicp dataset --source DIR/rosbag2` on `dbicp sim` output: the bag's only pose topic
    (/ground_truth) is the ground truth, the environment label is the world kind of the
    sim.json beside it, and the registrations are those of the same simulated source."""
    sim_out = tmp_path / "sim"
    assert cli.main(["sim", "--world", "street", "--sensor", "vlp16", "--scans", "3", "--seed", "3",
                     "--out", str(sim_out), "--format", "rosbag2", "--storage", "mcap"]) == 0
    assert SequenceSource(str(sim_out / "rosbag2")).environment == "street"
    assert SequenceSource(str(sim_out / "rosbag2"), environment="yard").environment == "yard"
    capsys.readouterr()
    out = tmp_path / "data"
    assert cli.main(["dataset", "--output", str(out), "--source", str(sim_out / "rosbag2"),
                     "--strategy", "paper", "--guesses", "1", "--shard-size", "2", "--no-progress"]) == 0
    dataset = load_dataset(out, verify=True)
    assert dataset.sources[0]["environment"] == "street" and dataset.sources[0]["options"] == {}
    arrays = dataset.arrays(["environment", "T_gt"])
    assert list(arrays["environment"]) == ["street", "street"]
    simulated = SimulatedSource(world="street", sensor="vlp16", num_scans=3, seed=3).open()
    np.testing.assert_allclose(arrays["T_gt"][1], relative_motion(simulated, 1, 2), atol=1e-6)


def test_v2_preset_keeps_the_10_neighbour_chain_and_config_gives_the_nodes():
    """--preset v2 builds on the 10-neighbour, one-pass chain of the paper (the one
    realtime.pt records); --config config/covariance_node.yaml replaces it with the node's
    chain, the one v2_4.pt records."""
    import argparse

    from dbicp_ros.commands.dataset import add_parser, settings_from_args

    repo = Path(__file__).resolve().parents[3]
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    base = ["dataset", "--output", "unused", "--sim-world", "street", "--preset", "v2"]
    ten = json.loads((repo / "models" / "realtime.json").read_text())
    assert settings_from_args(parser.parse_args(base)).icp_config == ICPConfig.from_record(ten["icp_config"])
    node = settings_from_args(parser.parse_args([*base, "--config", str(repo / "config" / "covariance_node.yaml")]))
    v2_4 = json.loads((repo / "models" / "v2_4.json").read_text())
    assert node.icp_config == ICPConfig.from_record(v2_4["icp_config"]) == ICPConfig()
    assert (ten["icp_config"]["normal_neighbours"], v2_4["icp_config"]["normal_neighbours"]) == (10, 30)
    assert ICPConfig.from_record(ten["icp_config"]).fine_correspondence_distance == 0.0
    assert v2_4["icp_config"]["fine_correspondence_distance"] == 0.5


def test_realtime_preset_is_the_shipped_models_recipe():
    """--preset realtime builds with the strategy and ICP settings models/realtime.pt
    records, and 4 guesses per pair."""
    import argparse

    from dbicp_ros.commands.dataset import add_parser, settings_from_args

    repo = Path(__file__).resolve().parents[3]
    metadata = json.loads((repo / "models" / "realtime.json").read_text())
    parser = argparse.ArgumentParser()
    add_parser(parser.add_subparsers())
    args = parser.parse_args(["dataset", "--output", "unused", "--sim-world", "street", "--preset", "realtime"])
    settings = settings_from_args(args)
    assert settings.strategy.to_dict() == metadata["initial_guess_strategy"]
    assert settings.icp_config == ICPConfig.from_record(metadata["icp_config"])
    assert settings.icp_config.fine_correspondence_distance == 0.0  # one pass, as realtime.pt's data
    assert settings.guesses == 4
    # Explicit options override the preset; without it the documented defaults apply.
    args = parser.parse_args(["dataset", "--output", "unused", "--sim-world", "street", "--preset", "realtime",
                              "--paper-fraction", "0.6", "--guesses", "2"])
    settings = settings_from_args(args)
    assert settings.strategy.paper_fraction == 0.6 and settings.guesses == 2
    settings = settings_from_args(parser.parse_args(["dataset", "--output", "unused", "--sim-world", "street"]))
    assert settings.strategy.to_dict()["name"] == "constant-velocity" and settings.guesses == 2
    settings = settings_from_args(parser.parse_args(["dataset", "--output", "unused", "--sim-world", "street",
                                                     "--strategy", "mixture"]))
    assert settings.strategy.paper_fraction == 0.5

"""Epistemic shares of per_pair.csv files of `dbicp replay` runs (docs/node.md, \"Epistemic share\"), as JSON.

The replays: `dbicp sim --world W --sensor hdl64 --scans 30 --seed 950 --format kitti --out sim_W`,
`dbicp replay sim_W/kitti --methods model --no-plots --out shares/replay_W` for W in street, forest,
corridor, plain; nuScenes and Livox (`--end 40`) with `--init paper --inits 2`. Usage: python3 epistemic_shares_summary.py [FOLDER]."""
import csv, sys, numpy as np, json
FOLDER = sys.argv[1] if len(sys.argv) > 1 else "shares"  # where the replays wrote replay_W/
rows = {}
for name in ["street", "forest", "corridor", "plain", "nuscenes", "livox"]:
    path = f"{FOLDER}/replay_{name}/per_pair.csv"
    try:
        data = list(csv.DictReader(open(path)))
    except FileNotFoundError:
        continue
    for part in ("t", "r"):
        v = np.array([float(r[f"model_epistemic_share_{part}"]) for r in data if r.get(f"model_epistemic_share_{part}") not in (None, "", "nan")])
        rows[f"{name}_{part}"] = {"pairs": len(v), "median": round(float(np.median(v)), 4), "p95": round(float(np.percentile(v, 95)), 4),
                                  "max": round(float(v.max()), 4), "above_0.05": round(float((v > 0.05).mean()), 3),
                                  "above_0.35": round(float((v > 0.35).mean()), 3), "above_0.45": round(float((v > 0.45).mean()), 3)}
print(json.dumps(rows, indent=1))

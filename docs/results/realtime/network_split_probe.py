"""How the shipped model's network call divides (a probe of docs/benchmarks.md, eighth round).

The eager form of the node's network (`inference_network`: the file's weights, BatchNorm
folded), one torch thread, a random 2048-point pair with both clouds' levels given (what
the node passes), median of 200 calls after 20 warm-up calls, ms: the whole N = 20 call;
the geometry (mapping, kNN of the flow embedding, the reading-side groupings); sa1 and sa2
for both clouds and for the reading alone (the part that does not depend on T_hat); the
flow embedding to up2. The rest of the call is the N passes from the regression layer on.

    PYTHONPATH=. .venv/bin/python docs/results/realtime/network_split_probe.py
"""
import time, json, numpy as np, torch
from dbicp_ros.model.model_file import load_model
from dbicp_ros.model.runtime import inference_network
torch.set_num_threads(1)
module, meta = load_model("models/v2.pt")
net = inference_network(module, meta).eval()
rng = np.random.default_rng(0)
def cloud():
    p = rng.normal(size=(2048, 3)) * np.array([20, 20, 2]); return torch.tensor(p, dtype=torch.float32)
reading, reference = cloud(), cloud()
T = torch.eye(4, dtype=torch.float64); T[0, 3] = 0.5
def timeit(fn, n=200):
    for _ in range(20): fn()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter(); fn(); ts.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(ts))
with torch.no_grad():
    lr, lf = net.cloud_levels(reading), net.cloud_levels(reference)
    full = timeit(lambda: net.predict_with_levels(reading, reference, T, lr, lf, 20, -1))
    g = net._geometry(reading.unsqueeze(0), reference.unsqueeze(0), T.unsqueeze(0), lr, lf)
    feats = net._input_features(g)
    geometry = timeit(lambda: net._geometry(reading.unsqueeze(0), reference.unsqueeze(0), T.unsqueeze(0), lr, lf))
    def reading_sa():
        f1 = net.sa1(g["xyz0_1"], feats["f0_1"], g["xyz1_1"], None, g["idx_sa1_1"])
        return net.sa2(g["xyz1_1"], f1, g["xyz2_1"], None, g["idx_sa2_1"])
    rsa = timeit(reading_sa)
    sa12 = timeit(lambda: net._run_stages(g, feats, 0, 2))
    f2 = net._run_stages(g, feats, 0, 2)
    rest = timeit(lambda: net._run_stages(g, f2, 2, 9))
print(json.dumps({"eager_predict_with_levels_N20_ms": round(full, 3), "geometry_ms": round(geometry, 3),
                  "sa1_sa2_both_clouds_ms": round(sa12, 3), "sa1_sa2_reading_ms": round(rsa, 3),
                  "fe_to_up2_ms": round(rest, 3)}))

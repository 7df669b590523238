"""Probe: reduced precision for the network's call (docs/benchmarks.md, ninth round). Prints JSON.

The eager form of the shipped model (`inference_network`: the file's weights, BatchNorm
folded), one torch thread, a random 2048-point pair with both clouds' levels given, N = 20:
median ms of 60 calls after 10, in float32 and under `torch.autocast("cpu", bfloat16)`
(this CPU has AVX-512 bf16), and the largest relative difference of the aleatoric
covariance for the same seed. Dynamic int8 quantisation (`torch.ao.quantization.
quantize_dynamic` of the nn.Linear layers) does not apply as the network is written: its
folded first layers read `linear.weight` directly, which a quantised linear layer has as a
method (TypeError), so it was not timed.

    PYTHONPATH=. .venv/bin/python docs/results/realtime/precision_probe.py
"""
import time, numpy as np, torch, json
from dbicp_ros.model.model_file import load_model
from dbicp_ros.model.runtime import inference_network
torch.set_num_threads(1)
module, meta = load_model("models/v2_1.pt")
net = inference_network(module, meta).eval()
class BF16(torch.nn.Module):
    def __init__(self, net): super().__init__(); self.net = net
    def predict_with_levels(self, *a):
        with torch.autocast("cpu", dtype=torch.bfloat16):
            return self.net.predict_with_levels(*a)
q8 = BF16(net)
rng = np.random.default_rng(0)
def cloud():
    return torch.tensor(rng.normal(size=(2048, 3)) * np.array([20, 20, 2]), dtype=torch.float32)
pairs = [(cloud(), cloud()) for _ in range(5)]
T = torch.eye(4, dtype=torch.float64); T[0, 3] = 0.5
def timeit(fn, n=60):
    for _ in range(10): fn()
    ts = []
    for _ in range(n):
        t0 = time.perf_counter(); fn(); ts.append(time.perf_counter() - t0)
    return round(1e3 * float(np.median(ts)), 3)
with torch.no_grad():
    r, f = pairs[0]
    lr, lf = net.cloud_levels(r), net.cloud_levels(f)
    out = {}
    for name, m in (("float", net), ("autocast_bf16", q8)):
        out[name] = timeit(lambda: m.predict_with_levels(r, f, T, lr, lf, 20, 1))
    torch.manual_seed(1); a = net.predict_with_levels(r, f, T, lr, lf, 20, 1)
    torch.manual_seed(1); b = q8.predict_with_levels(r, f, T, lr, lf, 20, 1)
    out["max_rel_diff_cov_aleatoric"] = float((a[1] - b[1]).abs().max() / a[1].abs().max())
print(json.dumps(out))

"""Does the network's call share the processor with a Python thread? (probe of the
initial-guess record; not a benchmark.)

A thread calls LearnedCovariance.predict (N = 20, a random 2048-point pair) in a loop while
the main thread runs a pure-Python loop of 40 million additions. It prints the loop's time
alone and beside the model, and how many model calls finished meanwhile (alone, one call
takes about 3.7 ms with aot, 6.6 ms with compiled on the development machine).

    PYTHONPATH=. .venv/bin/python docs/results/v2/experiments/initial_guess_alignment/gil_probe.py MODEL.pt aot|compiled
"""
import sys, time, threading, numpy as np, torch
torch.set_num_threads(1)
from dbicp_ros.covariance.learned import LearnedCovariance
from dbicp_ros.registration import ICPConfig
model_path, rt = sys.argv[1], sys.argv[2]
est = LearnedCovariance(model_path, ICPConfig(), mc_samples=20, model_runtime=rt)
rng = np.random.default_rng(0)
r, f = rng.normal(size=(2048, 3)) * 10, rng.normal(size=(2048, 3)) * 10
def python_loop(n=40_000_000):
    x = 0
    for i in range(n): x += i
def timed(fn): t0 = time.perf_counter(); fn(); return time.perf_counter() - t0
alone = timed(python_loop)
stop = False; calls = [0]
def model_loop():
    while not stop:
        est.predict(r, f, np.eye(4), 1); calls[0] += 1
th = threading.Thread(target=model_loop); th.start(); time.sleep(0.2)
c0 = calls[0]; busy = timed(python_loop); c1 = calls[0]
stop = True; th.join()
print(f"{est.runtime}: python loop alone {alone:.3f}s, beside the model {busy:.3f}s; model calls meanwhile {c1 - c0}")

"""Environment throughput from Python against the Rust vector env, in the same run.

Random actions, Pick varying (3,2), both cameras RGB + segmentation at 64x64, 16 envs stepped
on 2 Rust threads (`docir.DocirVectorEnv`), rounds alternating with the Rust benchmark
(`bench_sim --vec-only`, the same envs, threads and scene) so both see the same machine.

    cargo build --release -p docir-sim --example bench_sim
    bash scripts/test-python.sh --release     # builds the optimised extension into .venv-py
    .venv-py/bin/python python/bench/bench_env.py --rounds 3

The last line is a JSON object.
"""

import argparse
import json
import os
import statistics
import subprocess
import time

import numpy as np

import docir


def python_rate(envs, threads, steps):
    env = docir.DocirVectorEnv(num_envs=envs, threads=threads, task="pick", target="varying",
                               cubes=3, plates=2, width=64, height=64)
    rng = np.random.default_rng(2)
    env.reset(seed=0)
    batches = max(steps // envs, 1)
    actions = rng.uniform(-1, 1, (batches, envs, 4)).astype(np.float32)
    actions[..., 3] = np.sign(actions[..., 3])
    for a in actions[:20]:
        env.step(a)
    t = time.perf_counter()
    for a in actions:
        env.step(a)
    return batches * envs / (time.perf_counter() - t)


def rust_rate(binary, envs, threads, steps):
    out = subprocess.run([binary, "--vec-only", "--envs", str(envs), "--threads", str(threads),
                          "--steps", str(steps), "--reps", "1", "--json"],
                         check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])["vec_steps_per_s_64"]


def main():
    here = os.path.dirname(os.path.abspath(__file__))
    p = argparse.ArgumentParser()
    p.add_argument("--envs", type=int, default=16)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--steps", type=int, default=16000)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--rust", default=os.path.join(here, "../../target/release/examples/bench_sim"))
    a = p.parse_args()
    py, rs = [], []
    for r in range(a.rounds):
        py.append(python_rate(a.envs, a.threads, a.steps))
        rs.append(rust_rate(a.rust, a.envs, a.threads, a.steps))
        print(f"round {r + 1}: python {py[-1]:,.0f} steps/s, rust {rs[-1]:,.0f} steps/s, "
              f"ratio {py[-1] / rs[-1]:.2f}")
    ratios = [x / y for x, y in zip(py, rs)]
    print(json.dumps({"envs": a.envs, "threads": a.threads, "size": 64, "scene": [3, 2],
                      "python_steps_per_s": [round(x) for x in py],
                      "rust_steps_per_s": [round(x) for x in rs],
                      "median_ratio": round(statistics.median(ratios), 3)}))


if __name__ == "__main__":
    main()

"""Learning curves of the Python PPO (ppo_docir.py) and the Rust trainer on the same cell.

    .venv-torch/bin/python python/examples/compare_curves.py \
        --python runs/ppo-py-s1/metrics.csv \
        --rust runs/grid/table1/pick-varying-2c1p/docir-s1/metrics.csv \
        --out docs/img/ppo-python-vs-rust.png

Training success (rolling, the last 100 episodes) and selection success against env steps.
"""

import argparse
import csv

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def python_curves(path):
    train, sel = [], []
    for row in csv.DictReader(open(path)):
        point = (int(row["step"]), float(row["value"]))
        if row["kind"] == "train_success":
            train.append(point)
        elif row["kind"] == "selection_success":
            sel.append(point)
    return train, sel


def rust_curves(path):
    train, sel = [], []
    for row in csv.DictReader(open(path)):
        step = int(float(row["global_step"]))
        if row.get("charts/success_rate"):
            train.append((step, float(row["charts/success_rate"])))
        if row.get("eval/success_rate"):
            sel.append((step, float(row["eval/success_rate"])))
    return train, sel


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--python", required=True)
    p.add_argument("--rust", required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--title", default="DOCIR, Pick, varying target, (2,1), seed 1")
    a = p.parse_args()
    fig, ax = plt.subplots(figsize=(7, 4), dpi=110)
    for name, (train, sel), colour in [("Rust trainer", rust_curves(a.rust), "tab:blue"),
                                       ("python/examples/ppo_docir.py", python_curves(a.python), "tab:orange")]:
        ax.plot(*zip(*train), color=colour, label=f"{name}: training (last 100 episodes)")
        ax.plot(*zip(*sel), "o--", color=colour, label=f"{name}: selection (50 episodes)")
    ax.set_xlabel("env steps")
    ax.set_ylabel("success")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(a.title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(a.out)


if __name__ == "__main__":
    main()

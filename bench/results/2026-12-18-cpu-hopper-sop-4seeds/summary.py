"""Per-seed figures of a multi-seed run's eval.csv: the return at the last evaluation, the mean of
the last five evaluations, the best evaluation; then mean ± std (population) over seeds.

python summary.py RUN_DIR/eval.csv
"""

import csv
import sys

import numpy as np

rows = list(csv.DictReader(open(sys.argv[1])))
seeds = sorted({int(r["seed"]) for r in rows})
curves = {
    s: [(int(r["env_steps"]), float(r["return_mean"])) for r in rows if int(r["seed"]) == s] for s in seeds
}
table = {"last": [], "last5": [], "best": []}
for s, curve in curves.items():
    steps, ret = zip(*sorted(curve))
    table["last"].append(ret[-1])
    table["last5"].append(float(np.mean(ret[-5:])))
    table["best"].append(max(ret))
    last5 = np.mean(ret[-5:])
    print(f"seed {s}: at {steps[-1]:,} {ret[-1]:.0f}; last five mean {last5:.0f}; best {max(ret):.0f}")
for k, v in table.items():
    print(f"{k}: {np.mean(v):.0f} ± {np.std(v):.0f} (per seed {', '.join(f'{x:.0f}' for x in v)})")

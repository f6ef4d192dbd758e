import json, sys
from math import comb
def load(path):
    return {e["seed"]: e for e in json.load(open(path))["episodes"]}
runs = {
    "s9 mctd_b16 (translation)": "results/PegInsertionSide-v1/session9/mctd_b16/mctd_b16.json",
    "s10 mctd_b16 refine+path": "results/PegInsertionSide-v1/session10/mctd_b16_refine_path/mctd_b16.json",
    "s10 mctd_b16 (turning only)": "results/PegInsertionSide-v1/session10/mctd_b16_turning/mctd_b16.json",
}
data = {k: load(v) for k, v in runs.items()}
seeds = sorted(set.intersection(*(set(d) for d in data.values())))
print(len(seeds), "common seeds", seeds[0], seeds[-1])
for k, d in data.items():
    print(k, "success", sum(d[s]["success_any"] for s in seeds), "lifted", sum(d[s]["max_lift_height"] > 0.02 for s in seeds))
names = list(data)
for i in range(len(names)):
    for j in range(i + 1, len(names)):
        a, b = data[names[i]], data[names[j]]
        ao = sum((a[s]["max_lift_height"] > 0.02) and not (b[s]["max_lift_height"] > 0.02) for s in seeds)
        bo = sum((b[s]["max_lift_height"] > 0.02) and not (a[s]["max_lift_height"] > 0.02) for s in seeds)
        n, k = ao + bo, min(ao, bo)
        p = min(1.0, 2 * sum(comb(n, x) for x in range(k + 1)) / 2 ** n) if n else 1.0
        print(f"lifted: {names[i]} alone {ao}, {names[j]} alone {bo}, p {p:.3f}")

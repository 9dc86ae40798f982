"""The README's results table from the reports written by scripts/reproduce.sh.

    python scripts/results_table.py runs/
"""

import json
import sys
from pathlib import Path


def load(p):
    p = Path(p)
    return json.loads(p.read_text()) if p.exists() else None


def pct(x):
    return "-" if x is None else f"{100 * x:.1f} %"


def deg(x):
    return "-" if x is None else f"{x:.2f} deg"


runs = Path(sys.argv[1] if len(sys.argv) > 1 else "runs")
rows = [("paper (real data, its two CNNs)", "97.3 %", "99 %", "-", "9.15 deg", "-", "-", "-", "-")]
cls_t, cls_o = load(runs / "classify/report-test/report.json"), load(runs / "classify/report-ood/report.json")
ori_t, ori_o = load(runs / "orient/report-test/report.json"), load(runs / "orient/report-ood/report.json")
mt_t, mt_o = load(runs / "multitask/report-test/report.json"), load(runs / "multitask/report-ood/report.json")
svm = load(runs / "svm/baseline.json")


def g(rep, k):
    return None if rep is None else rep.get(k)


if cls_t:
    rows.append(("echomark, two networks (classify + orient)", pct(g(cls_t, "accuracy")), pct(g(cls_t, "empty_accuracy")),
                 pct(g(cls_t, "dish_accuracy")), deg(g(ori_t, "orientation_rmse_deg")), pct(g(cls_o, "accuracy")),
                 pct(g(cls_o, "empty_accuracy")), pct(g(cls_o, "dish_accuracy")), deg(g(ori_o, "orientation_rmse_deg"))))
if cls_t and cls_t.get("prior_correction"):
    pt, po = cls_t["plain_argmax"], (cls_o or {}).get("plain_argmax", {})
    rows.append(("echomark, two networks, plain argmax (the paper's rule)", pct(pt["accuracy"]),
                 pct(pt["empty_accuracy"]), pct(pt["dish_accuracy"]), deg(g(ori_t, "orientation_rmse_deg")),
                 pct(po.get("accuracy")), pct(po.get("empty_accuracy")), pct(po.get("dish_accuracy")),
                 deg(g(ori_o, "orientation_rmse_deg"))))
if mt_t:
    rows.append(("echomark, multitask (one trunk, two heads)", pct(g(mt_t, "accuracy")), pct(g(mt_t, "empty_accuracy")),
                 pct(g(mt_t, "dish_accuracy")), deg(g(mt_t, "orientation_rmse_deg")), pct(g(mt_o, "accuracy")),
                 pct(g(mt_o, "empty_accuracy")), pct(g(mt_o, "dish_accuracy")), deg(g(mt_o, "orientation_rmse_deg"))))
mw_t, mw_o = load(runs / "multitask-w10/report-test/report.json"), load(runs / "multitask-w10/report-ood/report.json")
if mw_t:
    rows.append(("echomark, multitask, orientation weight 10", pct(g(mw_t, "accuracy")), pct(g(mw_t, "empty_accuracy")),
                 pct(g(mw_t, "dish_accuracy")), deg(g(mw_t, "orientation_rmse_deg")), pct(g(mw_o, "accuracy")),
                 pct(g(mw_o, "empty_accuracy")), pct(g(mw_o, "dish_accuracy")), deg(g(mw_o, "orientation_rmse_deg"))))
if svm:
    o = svm["other_tests"][0] if svm.get("other_tests") else {}
    rows.append(("SVM on spectral features (the prior work's method)", pct(svm["accuracy"]), pct(svm["empty_accuracy"]),
                 pct(svm.get("dish_accuracy")), "-", pct(o.get("accuracy")), pct(o.get("empty_accuracy")),
                 pct(o.get("dish_accuracy")), "-"))
print("| model | accuracy | empty | dishes | orientation RMSE | OOD accuracy | OOD empty | OOD dishes | OOD orientation RMSE |")
print("|---|---|---|---|---|---|---|---|---|")
for r in rows:
    print("| " + " | ".join(r) + " |")
if cls_t:
    print()
    print("| class | " + " | ".join(cls_t["per_class"]) + " |")
    print("|---|" + "---|" * len(cls_t["per_class"]))
    for rep, name in ((cls_t, "recall (test)"), (cls_o, "recall (OOD)")):
        if rep:
            print(f"| {name} | " + " | ".join(pct(v["recall"]) for v in rep["per_class"].values()) + " |")
    print(f"| precision (test) | " + " | ".join(pct(v["precision"]) for v in cls_t["per_class"].values()) + " |")
    if ori_t:
        print(f"| orientation RMSE (test) | " + " | ".join(f"{ori_t['orientation_rmse_per_class'].get(n, float('nan')):.1f}"
                                                       for n in list(cls_t["per_class"])[:-1]) + " | - |")

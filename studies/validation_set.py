"""The project track's validation set beside the cycles it must not touch: ``python -m studies.validation_set``.

1. Coverage: speed and acceleration ranges (max, 99th / 1st percentiles) of the training cycle, of the validation
   micro-trip cycles (``cycles.micro_trips``), of the mix's further training cycles and, for comparison only, of
   the reported cycles.
2. Each shipped project-track policy (``checkpoints/project/<algo>_seed<k>.pt``, or ``--checkpoints``, e.g.
   ``checkpoints/history/whvc_only``) scored by ``evaluation.validate`` on the training cycle's own validation episodes
   (rotations of WHVC urban) and on the micro-trip cycles: violation steps per episode and the score [kg]. Nothing
   here reads a reported cycle's result; the reported cycles enter part 1 only, as the ranges the validation set must cover."""
import argparse
import json
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

import numpy as np

import cycles
import evaluation
import hev_model as hm
from pasac_lag_hev import policies

MICRO = tuple(c for c in cycles.VALIDATION if c.startswith(cycles.MICRO))  # micro0-7, seeds fixed in advance
MIX = cycles.MIX  # the mix's training cycles (decision 23b): not MICRO's
REPORTED = ("hd_udds", "chtc_lt", "je05", "hhddt", "whvc_full", "hhddt_transient")


def coverage(names) -> dict:
    """Speed [km/h] and acceleration [m/s^2] ranges of the cycles ``names`` taken together."""
    traces = [cycles.load(n) for n in names]
    v, a = np.concatenate([c.speed / cycles.KMH for c in traces]), np.concatenate([c.accel for c in traces])
    return {"v_max": round(float(v.max()), 1), "v_p99": round(float(np.percentile(v, 99)), 1),
            "a_max": round(float(a.max()), 2), "a_p99": round(float(np.percentile(a, 99)), 2),
            "a_min": round(float(a.min()), 2), "a_p1": round(float(np.percentile(a, 1)), 2),
            "share_above_66_kmh": round(float(np.mean(v > 66.2)), 3)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoints", type=Path, default=ROOT / "checkpoints" / "project", help="folder of the policies")
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(10)), help="seeds to score")
    parser.add_argument("--algos", nargs="+", default=["pasac-lag", "pasac"], help="algorithms to score")
    parser.add_argument("--json", action="store_true", help="print JSON instead of the tables")
    ns = parser.parse_args()
    out = {"coverage": {"training (whvc)": coverage(["whvc"]), "validation (micro0-7)": coverage(MICRO),
                        "training mix (micro1000-1014)": coverage(MIX),
                        **{n: coverage([n]) for n in REPORTED}}, "policies": []}
    for algo in ns.algos:
        for seed in ns.seeds:
            path = ns.checkpoints / f"{algo}_seed{seed}.pt"
            if not path.is_file():
                continue
            act, meta = policies.load_policy(path)
            params = hm.HEVParams(loss_on_regen=meta["loss_on_regen"])
            old, new = (evaluation.validate(evaluation.rl_policy(act), c, params) for c in (meta["cycle"], MICRO))
            out["policies"].append({"algo": algo, "seed": seed, "old_psi": old["cost"], "old_score": old["score"],
                                    "micro_psi": new["cost"], "micro_score": new["score"]})
    if ns.json:
        print(json.dumps(out, indent=2))
        return
    keys = list(next(iter(out["coverage"].values())))
    print(f"{'cycles':30s}" + "".join(f"{k:>19s}" for k in keys))
    for name, c in out["coverage"].items():
        print(f"{name:30s}" + "".join(f"{c[k]:>19}" for k in keys))
    print(f"\n{'policy':18s}{'psi/ep (whvc)':>18s}{'score (whvc)':>13s}{'psi/ep (micro)':>16s}{'score (micro)':>15s}")
    for r in out["policies"]:
        print(f"{r['algo'] + ' s' + str(r['seed']):18s}{r['old_psi']:>18.2f}{r['old_score']:>13.4f}"
              f"{r['micro_psi']:>16.2f}{r['micro_score']:>15.4f}")


if __name__ == "__main__":
    main()

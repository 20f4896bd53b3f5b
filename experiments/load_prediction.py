"""Do the planned contacts already say which hypotheses realisation will reject? (issue 13)

Runs the Fig. 6 pipeline of one row (``fig6.py``'s problem and settings, no dynamic test) and
logs every hypothesis handed to realisation: its planned contacts' exact Q, their force
resistance through the centre of mass (``quality.force_resistance_exact``, what the load check
reads on the realised contacts), their centroid's distance from the centre of mass, and
realisation's verdict with the realised contacts' force resistance.
Prints, per verdict, the quantiles of the planned values, and how many of the hypotheses a
planned-contact threshold would have kept of those accepted and of those rejected for load.

    python experiments/load_prediction.py --case waschmittel:r2 --chains 256 --rounds 3 --json OUT.json
"""

from __future__ import annotations

import argparse
from pathlib import Path

import jax
import numpy as np

import provenance  # experiments/provenance.py

from fsjax import dynamic, quality, realisation, search
from fsjax.grasps import Reason


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", default="waschmittel:r2")
    ap.add_argument("--chains", type=int, default=256)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--mu", type=float, default=search.DEFAULT_MU)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args()
    obj, radius = a.case.split(":")
    problem = search.prepare(obj, radius=radius, mu=a.mu, memo_tuples=20 ** 3, pad_units=8192)
    rz = realisation.for_problem(problem)
    kernels = realisation.Kernels.build(rz)
    scene = dynamic.DynamicScene.build(rz)
    settle = dynamic.settle_check(scene, use_mjx=False)
    log = []

    def realise(positions, normals):
        r = realisation.realise(rz, problem.manifold, positions, normals, kernels=kernels, settle=settle)
        log.append(dict(positions=np.asarray(positions), normals=np.asarray(normals), reason=r["reason"].copy(),
                        fr_realised=r["force_resistance"].copy()))
        return r

    batch = search.synthesize(problem, jax.random.PRNGKey(a.seed), a.chains, search.Params.default(),
                              search.SearchSettings(max_iter=100), max_rounds=a.rounds, realise=realise,
                              progress=True, realise_group=realisation.hypotheses_per_call(rz))
    cloud = problem.cloud
    pos = np.concatenate([e["positions"] for e in log])
    nrm = np.concatenate([e["normals"] for e in log])
    reason = np.concatenate([e["reason"] for e in log])
    fr_real = np.concatenate([e["fr_realised"] for e in log])
    q = quality.l1_quality_exact(pos, nrm, center=cloud.centroid, mu=problem.mu, radius=cloud.radius,
                                 num_edges=problem.num_edges)
    fr = quality.force_resistance_exact(pos, nrm, center=cloud.centroid, mu=problem.mu,
                                        num_edges=problem.num_edges)
    # Roa and Suarez's distance between the contacts' centroid and the centre of mass
    dcc = np.linalg.norm(pos.mean(axis=1) - cloud.centroid, axis=1)
    names = {int(v): Reason(v).name for v in np.unique(reason)}
    out = dict(case=a.case, chains=a.chains, rounds=a.rounds, hypotheses=int(len(reason)),
               funnel=batch.stats["funnel"], hold_ratio=rz.settings.hold_ratio, verdicts={})
    print(f"{len(reason)} hypotheses realised; hold_ratio {rz.settings.hold_ratio}")
    for v, name in names.items():
        m = reason == v
        qs = lambda x: [float(t) for t in np.nanquantile(x[m], [0.1, 0.25, 0.5, 0.75, 0.9])]  # noqa: E731
        out["verdicts"][name] = dict(n=int(m.sum()), planned_q=qs(q), planned_fr=qs(fr), realised_fr=qs(fr_real),
                                  centroid_mm=qs(1e3 * dcc))
        print(f"{name:>12} {int(m.sum()):5d}  planned Q p10..p90 {np.round(qs(q), 4)}  planned FR {np.round(qs(fr), 3)}"
              f"  realised FR {np.round(qs(fr_real), 3)}  centroid to COM mm {np.round(qs(1e3 * dcc), 1)}")
    ok, weak = reason == Reason.ACCEPTED, reason == Reason.WEAK
    out["thresholds"] = []
    for t in (0.0, 0.05, 0.075, 0.1, 0.125, 0.15):
        keep = fr >= t
        row = dict(planned_fr_at_least=t, kept=int(keep.sum()), accepted_kept=int((keep & ok).sum()),
                   weak_kept=int((keep & weak).sum()), accepted=int(ok.sum()), weak=int(weak.sum()))
        out["thresholds"].append(row)
        print(row)
    if a.json:
        out.update(device=jax.default_backend(), commit=provenance.commit())
        provenance.write_json(a.json.parent, a.json.name, out)
        np.savez_compressed(a.json.with_suffix(".npz"), positions=pos, normals=nrm, reason=reason,
                            planned_q=q, planned_fr=fr, realised_fr=fr_real, centroid=cloud.centroid)


if __name__ == "__main__":
    main()

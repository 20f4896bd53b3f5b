"""How far the Barrett's flexion should run for fingertip grasps, with rounded fingertips.

    python experiments/rounded_tips.py --flex 1.0 1.6 2.0 --mu 0.5 1.0

For each upper flexion limit (the spread stays within the authors' planner's limit) and μ:
the manifold sampler's acceptance and the share passing each rule, and the pairwise spans of
the kept samples' grasp contacts (``Hand.grasp_contacts``).  Writes ``rounded_tips.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from pathlib import Path

import jax
import numpy as np

import provenance  # experiments/provenance.py

from fsjax import hand as hands
from fsjax.reachability import ReachabilitySettings, sample_manifold

ROOT = Path(__file__).resolve().parents[1]


@dataclasses.dataclass(frozen=True)
class RoundedTipsSettings:
    samples: int = 20_000
    batch: int = 16_384


def spans_mm(pos: np.ndarray) -> dict:
    d = 1e3 * np.linalg.norm(pos[:, [0, 0, 1]] - pos[:, [1, 2, 2]], axis=-1)
    return {name: [float(x) for x in (d[:, i].min(), *np.percentile(d[:, i], [5, 50]))]
            for i, name in enumerate(("d01", "d02", "d12"))}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--flex", type=float, nargs="+", default=[1.0, 1.6, 2.0])
    ap.add_argument("--mu", type=float, nargs="+", default=[0.5, 1.0])
    ap.add_argument("--out", type=Path, default=ROOT / "experiments" / "results")
    args = ap.parse_args(argv)
    s = RoundedTipsSettings()
    base = hands.barrett()
    rows = []
    for flex in args.flex:
        hand = dataclasses.replace(base, grasp_upper=np.array([hands.BARRETT_GRASP_UPPER[0], flex, flex, flex]))
        for mu in args.mu:
            t0 = time.perf_counter()
            d = sample_manifold(hand, ReachabilitySettings(num_samples=s.samples, batch=s.batch), mu=mu)
            rows.append(dict(flex_upper=flex, mu=mu, acceptance=float(d["acceptance"]),
                             survival=[float(x) for x in d["survival"]], spans_mm=spans_mm(d["positions"]),
                             seconds=time.perf_counter() - t0))
            print(rows[-1], flush=True)
    result = dict(experiment="rounded_tips", date=time.strftime("%Y-%m-%d"), commit=provenance.commit("fsjax"),
                  device=str(jax.devices()[0]), settings=dataclasses.asdict(s),
                  rules=["apart", "palm clear", "force closed at half of mu", "no self-collision"], rows=rows)
    provenance.write_json(args.out, "rounded_tips.json", result)


if __name__ == "__main__":
    main()

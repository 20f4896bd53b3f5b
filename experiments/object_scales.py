"""Fingertip units (Eq. 2) of the plane and the spoon against their size, to choose the bundled
scales (``fsjax/data/objects/README.md``).

Both meshes are scaled uniformly, over the real range of their kind:

  plane  wingspan 0.15-0.60 m: toy and display models of a high-wing light aircraft
         (about 11 m real span: 1:72 is 0.15 m, 1:18 is 0.61 m)
  spoon  length 0.15-0.30 m: teaspoon to serving spoon (the YCB spoon is 0.186 m)

Each size is counted at r1 and r2 on clouds of several sampling seeds (seed 0 is the one of
``units_counts.md``), beside the paper's counts (Fig. 6: plane 579 / 96, spoon 91 / 49).

    .venv/bin/python experiments/object_scales.py [--out experiments/results]

Writes ``object_scales.json`` (every count) and ``object_scales.md`` (the table) to ``--out``.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
from pathlib import Path

import numpy as np

import provenance  # noqa: E402  (experiments/provenance.py)
from fsjax.fingertip import FINGERTIP_RADII, FingertipSettings, fingertip_space
from fsjax.pointcloud import DEFAULT_NUM_POINTS, OBJECT_SCALES, load_mesh, load_object

PAPER_COUNTS = {"plane": (579, 96), "spoon": (91, 49)}  # Fig. 6: units at r1 / r2


@dataclasses.dataclass(frozen=True)
class ScanSettings:
    """What the scan counts.

    Attributes:
      plane_spans: wingspans (m), the mesh's y extent.
      spoon_lengths: spoon lengths (m), the mesh's x extent.
      seeds: surface-sampling seeds per size.
      num_points: surface samples per cloud (``load_object``'s default).
      min_units: rows with fewer units at either radius are flagged.
    """

    plane_spans: tuple[float, ...] = (0.15, 0.20, 0.25, 0.30, 0.35, 0.40, 0.45, 0.50, 0.55, 0.60)
    spoon_lengths: tuple[float, ...] = tuple(round(0.15 + 0.01 * i, 2) for i in range(16))
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4)
    num_points: int = DEFAULT_NUM_POINTS
    min_units: int = 20


# The mesh axis whose extent is the size: the plane's wingspan is y, the spoon's length x.
SIZE_AXIS = {"plane": 1, "spoon": 0}


def count(cloud, radius) -> tuple[int, int | None]:
    """(units, candidates) of Eq. (2); 0 units where none passes."""
    try:
        space = fingertip_space(cloud, radius, FingertipSettings())
    except ValueError as error:
        if "no fingertip unit" not in str(error):
            raise
        return 0, None  # the error does not return the candidate count
    return len(space), len(space.cloud)


def scan(name: str, sizes, settings: ScanSettings) -> list[dict]:
    """The counts at every size, and at the bundled scale (its row has ``bundled: True``)."""
    file_size = float(load_mesh(name, scale=1.0).extents[SIZE_AXIS[name]])
    factors = {round(size, 6): size / file_size for size in sizes}
    bundled = OBJECT_SCALES[name][SIZE_AXIS[name]]
    factors[round(bundled * file_size, 6)] = bundled  # the bundled object exactly
    rows = []
    for size, factor in sorted(factors.items()):
        row = {"object": name, "size_m": size, "scale": factor, "bundled": factor == bundled,
               "seeds": list(settings.seeds)}
        for key, radius in FINGERTIP_RADII.items():
            counts = [count(load_object(name, num_points=settings.num_points, seed=seed,
                                        scale=factor), radius) for seed in settings.seeds]
            row[key] = [c[0] for c in counts]
            row[f"{key}_candidates"] = [c[1] for c in counts]
        rows.append(row)
        print(f"{name:6s} {size:5.2f} m  r1 {row['r1']}  r2 {row['r2']}")
    return rows


def table(rows, settings: ScanSettings) -> str:
    name = rows[0]["object"]
    p1, p2 = PAPER_COUNTS[name]
    lines = [
        f"| {name} size (m) | r1 units / candidates | r1 mean ± sd | r2 units / candidates "
        f"| r2 mean ± sd "
        f"| r1/r2 (means) | < {settings.min_units} units |",
        "|---|---|---|---|---|---|---|",
    ]
    for row in rows:
        r1, r2 = np.asarray(row["r1"], float), np.asarray(row["r2"], float)
        ratio = f"{r1.mean() / r2.mean():.1f}" if r2.mean() > 0 else "–"
        low = [k for k, v in (("r1", r1), ("r2", r2)) if v.mean() < settings.min_units]
        size = f"**{row['size_m']:.3f}** (bundled)" if row["bundled"] else f"{row['size_m']:.2f}"
        lines.append(
            f"| {size} | {_cell(row, 'r1')} | {r1.mean():.0f} ± {r1.std():.0f} "
            f"| {_cell(row, 'r2')} | {r2.mean():.1f} ± {r2.std():.1f} "
            f"| {ratio} | {', '.join(low) or 'no'} |")
    lines.append(f"| paper (Fig. 6) | {p1} | | {p2} | | {p1 / p2:.1f} | |")
    return "\n".join(lines)


def _cell(row, key) -> str:
    units, candidates = row[key][0], row[f"{key}_candidates"][0]
    return f"{units} / {candidates}" if candidates is not None else "0"


def main(argv=None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="experiments/results", help="folder for the results")
    args = parser.parse_args(argv)
    settings = ScanSettings()
    result = {
        "meta": {"commit": provenance.commit("fsjax", "experiments/object_scales.py"),
                 "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
                 "lam": FingertipSettings().lam, "radii_m": dict(FINGERTIP_RADII),
                 "paper": PAPER_COUNTS},
        "settings": dataclasses.asdict(settings),
        "plane": scan("plane", settings.plane_spans, settings),
        "spoon": scan("spoon", settings.spoon_lengths, settings),
    }
    out = Path(args.out)
    provenance.write_json(out, "object_scales.json", result)
    md = out / "object_scales.md"
    md.write_text(
        "# Plane and spoon: fingertip units against size\n\n"
        f"Written by `experiments/object_scales.py` (commit {result['meta']['commit']}, "
        f"{result['meta']['date'][:10]}); raw numbers in `object_scales.json`. Counts of Eq. (2) "
        f"at r1 = 11.5 mm and r2 = 26 mm with `FingertipSettings()` "
        f"(λ = {result['meta']['lam']}), on "
        f"clouds of {settings.num_points:,} samples, seeds {list(settings.seeds)}. "
        "Cells \"units / candidates\" are seed 0, the seed of `units_counts.md` (a bare 0: no "
        "unit passed). Sizes: plane = wingspan (mesh y), spoon = "
        "length (mesh x); both scaled uniformly.\n\n"
        "## Plane (Princeton 61, a high-wing light aircraft)\n\n"
        + table(result["plane"], settings) + "\n\n"
        "## Spoon (YCB 031)\n\n"
        + table(result["spoon"], settings) + "\n")
    print(f"wrote {md}")
    return result


if __name__ == "__main__":
    main()

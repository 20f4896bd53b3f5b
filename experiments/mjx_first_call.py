"""A fresh process's first MJX dynamic test on the tests' block case: run it twice with one
cache folder (the first exports and compiles, the second loads).

    FSJAX_CACHE_DIR=$(mktemp -d) PYTHONPATH=tests python experiments/mjx_first_call.py   # x2
"""

from __future__ import annotations

import time

T0 = time.perf_counter()

import numpy as np  # noqa: E402

from cases import DYNAMIC_ROWS, make_dynamic_case  # noqa: E402  (tests/cases.py)

from fsjax import dynamic  # noqa: E402
from fsjax._cache import enable_compilation_cache  # noqa: E402
from fsjax.hand import barrett  # noqa: E402


def main():
    enable_compilation_cache()
    rz, ds, b = make_dynamic_case(barrett())
    t1 = time.perf_counter()
    d = dynamic.dynamic_test(b, rz, ds, use_mjx=True, chunk=DYNAMIC_ROWS).realised
    print(f"case {t1 - T0:.1f} s, first MJX call {time.perf_counter() - t1:.1f} s, verdicts "
          f"{d['dynamic_stable'].tolist()}, displacement {np.round(d['displacement'][:2], 6).tolist()}", flush=True)


if __name__ == "__main__":
    main()

import os, sys, time
sys.path.insert(0, "tests")
import numpy as np, jax
from fsjax import dynamic as D
from fsjax.hand import barrett
from cases import make_dynamic_case, DYNAMIC_ROWS
rz, ds, b = make_dynamic_case(barrett())
t = time.time()
r = D.dynamic_test(b, rz, ds, use_mjx=True, chunk=DYNAMIC_ROWS).realised
print(os.environ.get("TAG"), "first MJX dynamic_test (trace+compile+run) %.1f s" % (time.time() - t), r["displacement"][:2], r["settle_shift"][:2], flush=True)

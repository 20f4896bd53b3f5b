"""The pipeline's batches split over several devices give the grasps of one device."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import sharding_job
from fsjax import _batch

HERE = Path(__file__).resolve().parent
# per-device batches of other sizes fuse and round differently: the last float32 bits differ
CONTINUOUS = ("theta", "realised_hand_qpos", "realised_hand_pos", "realised_contacts", "realised_rho")
# ... and a contact simulation carries such a difference on (MJX keeps the nearest collision
# pairs, whose order a rounding can swap): the dynamic test's worst displacement (m) and
# rotation (rad) agree to these, far inside its 20 mm and 15 degree limits; its verdicts exactly
SIMULATED = {"displacement": 1e-4, "rotation": 1e-3}


def test_four_host_devices_give_the_grasps_of_one(tmp_path):
    """Search, realisation and the MJX dynamic test with every batch on a mesh of four CPU
    devices (``--xla_force_host_platform_device_count=4``, the one-device programs' exports
    partitioned), against the same job here on one:
    the same units, verdicts, rounds and funnel; the continuous outputs to float32 rounding."""
    # one device first: its calls export the programs (those earlier tests have not), which
    # the four-device job then loads and the compiler partitions, rather than tracing them
    one = sharding_job.run()
    out = tmp_path / "four.npz"
    env = dict(os.environ)
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=4").strip()
    env["PYTHONPATH"] = os.pathsep.join([str(HERE), str(HERE.parent), env.get("PYTHONPATH", "")])
    done = subprocess.run([sys.executable, str(HERE / "sharding_job.py"), str(out)], env=env,
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    # every stage ran: chains realised (the bunny's coarse sphere fit leaves their contacts off
    # the object, so both realisation kernels and a second round run), grasps simulated
    assert int(one["devices"]) == 1 and (one["realised_reason"] >= 0).sum() >= 8
    assert np.all(one["rounds"] == 2) and one["dynamic_stable"].any() and not one["dynamic_stable"].all()
    with np.load(out) as four:
        assert int(four["devices"]) == 4
        # the search and the MJX kernel ran on the mesh from the exports the run above left
        assert int(four["traced"]) == 0
        for k, v in one.items():
            if k in ("devices", "traced"):
                continue
            if k in CONTINUOUS:
                np.testing.assert_allclose(four[k], v, rtol=1e-4, atol=1e-5, err_msg=k)
            elif k in SIMULATED:
                np.testing.assert_allclose(four[k], v, rtol=0, atol=SIMULATED[k], err_msg=k)
            else:
                np.testing.assert_array_equal(four[k], v, err_msg=k)


def test_rows_split_evenly_or_say_why():
    with _batch.on_devices(1):
        assert _batch.num_shards() == 1 and _batch.rows_multiple(5) == 5
    with pytest.raises(ValueError, match="device"):
        with _batch.on_devices(_batch.num_shards() + 1):
            pass
    np.testing.assert_array_equal(_batch.pad_rows(np.arange(3), 5), [0, 1, 2, 0, 0])

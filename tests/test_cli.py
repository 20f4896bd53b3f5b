"""The main job end to end (``fsjax demo``) and ``fsjax synthesize``, at small sizes."""

from __future__ import annotations

import numpy as np

from fsjax.cli import main


def test_demo_runs_the_whole_pipeline(tmp_path, capsys, small_manifold_settings):
    out = tmp_path / "demo"
    rc = main(["demo", "--object", "bunny", "--radius", "r1", "--chains", "16", "--iters", "10",
               "--rounds", "2", "--manifold-samples", str(small_manifold_settings.num_samples),
               "--out", str(out)])
    printed = capsys.readouterr().out
    assert "accepted by final check" in printed and "rounds per accepted grasp" in printed
    assert (out / "fingertip_space_bunny.png").stat().st_size > 10_000
    with np.load(out / "grasps" / "grasps.npz") as z:
        accepted = z["accepted"]
        assert accepted.shape == (16,) and z["positions"].shape == (16, 3, 3)
        assert np.all((z["rounds"] >= 1) & (z["rounds"] <= 2))
        # every rejected chain says why; accepted ones carry an exact positive Q
        assert np.all(z["reason"][~accepted] > 0)
        assert np.all(z["quality"][accepted] > 0)
    # the exit status says whether anything was found, and so does the printout
    assert rc == (0 if accepted.any() else 1)
    if accepted.any():
        assert "realised, pads only" in printed
    else:
        assert "none found" in printed


def test_synthesize_bad_input_is_a_clear_error(capsys):
    assert main(["synthesize", "--object", "bunny", "--chains", "0", "--no-realise"]) == 2
    assert "num_chains must be >= 1" in capsys.readouterr().err

"""The main job end to end (``fsjax demo``) and ``fsjax synthesize``, at small sizes."""

from __future__ import annotations

import dataclasses
import json
import subprocess
import types
from pathlib import Path

import numpy as np
import trimesh

from fsjax import cli, evaluation
from fsjax.cli import main
from fsjax.grasps import GraspBatch, Reason
from fsjax.realisation import RealisationSettings

EXPERIMENTS_FOLDER = Path(__file__).resolve().parents[1] / "experiments"  # the checkout's


def test_demo_asks_for_grasps_that_hold(tmp_path, capsys, small_manifold_settings):
    """``fsjax demo``: grasps that pass the dynamic test too, the funnel, the time to the first
    grasp, the two pictures (the block of the test below, so its compiles serve)."""
    out = tmp_path / "demo"
    rc = main(["demo", "--object", "bunny", "--radius", "r1", "--grasps", "3", "--block", "16", "--iters", "10",
               "--rounds", "1", "--manifold-samples", str(small_manifold_settings.num_samples),
               "--out", str(out)])
    printed = capsys.readouterr().out
    for stage in ("hypotheses (all rounds)", "reachable (R <= threshold)", "realised, pads only",
                  "accepted chains", "dynamically stable", "grasps       3 of 3 found", "first grasp  after"):
        assert stage in printed
    assert rc == 0
    assert (out / "fingertip_space_bunny.png").stat().st_size > 10_000
    assert (out / "best_grasps.png").stat().st_size > 10_000
    with np.load(out / "grasps" / "grasps.npz") as z:
        # three grasps, each realised with force-closed contacts that bear the load, and held
        assert z["accepted"].shape == (3,) and z["positions"].shape == (3, 3, 3) and z["accepted"].all()
        assert np.all(z["quality"] > 1e-3) and np.all(z["quality_realised"] > 1e-3)
        assert np.all(z["realised_reason"] == Reason.ACCEPTED) and z["dynamic_stable"].all()
        assert np.all(z["force_resistance"] >= RealisationSettings().hold_ratio)
        # the funnel of every chain run is stored with the batch, each stage no larger than the one before
        f = [int(z[f"funnel_{k}"]) for k in ("hypotheses", "force_closed", "reachable", "collision_free",
                                               "realised", "realised_force_closed", "load_bearing", "settled",
                                               "accepted")]
        assert all(a >= b for a, b in zip(f, f[1:])) and f[-1] >= 3
        assert 3 <= int(z["funnel_dynamic"]) <= int(z["funnel_dynamic_tested"]) <= f[-1]
        assert float(z["friction"]) == 0.5


def test_synthesize_asks_for_grasps_not_chains(tmp_path, capsys, small_manifold_settings):
    common = ["synthesize", "--object", "bunny", "--radius", "r1", "--iters", "10", "--rounds", "1",
              "--manifold-samples", str(small_manifold_settings.num_samples), "--block", "16"]
    # more grasps than one block of 16 chains can give: the blocks' grasps are joined
    rc = main(common + ["--grasps", "20", "--max-chains", "80", "--out", str(tmp_path / "a")])
    printed = capsys.readouterr().out
    assert rc == 0 and "grasps       20 of 20 found" in printed
    with np.load(tmp_path / "a" / "grasps" / "grasps.npz") as z:
        assert z["accepted"].shape == (20,) and z["accepted"].all()
        assert np.all(np.isin(z["realised_reason"], (Reason.ACCEPTED, Reason.DROPPED)))  # tested after
        assert np.all(z["quality_realised"] > 1e-3)
        # realised without the contact optimisation (THROUGHPUT_SETTINGS): rho is the closing's
        np.testing.assert_array_equal(z["rho"], z["rho_init"])
        # a block gives at most 16: these 20 came from two or more blocks of different keys
        assert int(z["funnel_chains"]) in (32, 48, 64, 80) and int(z["funnel_accepted"]) >= 20
    # a budget too small for the request: what was found, and why not more
    rc = main(common + ["--grasps", "64", "--max-chains", "16", "--out", str(tmp_path / "b")])
    printed = capsys.readouterr().out
    assert rc == 1 and "within the budget of 16 chains (1 block of 16)" in printed
    with np.load(tmp_path / "b" / "grasps" / "grasps.npz") as z:
        found = len(z["accepted"])
        assert 0 < found <= 16 and z["accepted"].all() and int(z["funnel_chains"]) == 16
    assert f"grasps       {found} of 64 found" in printed


def test_bench_writes_records_and_a_plot(tmp_path, capsys, small_manifold_settings):
    """``fsjax bench`` (the sizes of the test above, so its compiles serve): a record with the
    issue's fields per case, a table line, and the plot."""
    rc = main(["bench", "--cases", "bunny:r1", "--grasps", "2", "--block", "16", "--iters", "10",
               "--manifold-samples", str(small_manifold_settings.num_samples), "--out", str(tmp_path)])
    printed = capsys.readouterr().out
    assert rc == 0 and "bunny" in printed and "held/s" in printed
    rec = json.loads((tmp_path / "e2e_cpu.json").read_text())["records"][-1]
    for key in ("device", "commit", "date", "stable_grasps_per_s", "dynamic_grasps_per_s", "warmup_s"):
        assert key in rec
    assert rec["stable"]["found"] == rec["dynamic"]["found"] == 2 and rec["stable_grasps_per_s"] > 0
    assert rec["dynamic"]["funnel"]["dynamic"] >= 2 and rec["block"] == 16
    assert (tmp_path / "e2e_cpu.png").stat().st_size > 5_000
    assert main(["bench", "--grasps", "0", "--out", str(tmp_path)]) == 2
    assert "--grasps must be >= 1" in capsys.readouterr().err


def test_synthesize_bad_input_is_a_clear_error(capsys):
    assert main(["synthesize", "--object", "bunny", "--chains", "0", "--no-realise"]) == 2
    assert "num_chains must be >= 1" in capsys.readouterr().err


def test_an_object_without_units_ends_with_a_saved_verdict(tmp_path, capsys):
    """A pebble smaller than the pad: no fingertip unit, so no grasp; the batch still saves."""
    path = tmp_path / "pebble.stl"
    trimesh.creation.icosphere(subdivisions=3, radius=0.006).export(path)
    rc = main(["synthesize", "--object", str(path), "--chains", "4", "--out", str(tmp_path / "out")])
    printed = capsys.readouterr().out
    assert rc == 1 and "none found" in printed and "no fingertip unit" in printed
    with np.load(tmp_path / "out" / "grasps" / "grasps.npz") as z:
        assert np.all(z["reason"] == Reason.NO_UNITS) and not z["accepted"].any()
        assert int(z["funnel_chains"]) == 4 and int(z["funnel_accepted"]) == 0


def test_summary_shares_count_every_chain_run():
    """``synthesize_grasps`` returns only the grasps it kept (2 here) while its funnel counts
    every chain it ran (13 of 16 accepted, 12 of them held): the shares are the funnel's."""
    batch = GraspBatch.unrun(2, 3, 4, Reason.ACCEPTED)
    funnel = dict(chains=16, hypotheses=16, accepted=13, dynamic=12)
    batch = dataclasses.replace(batch, accepted=np.ones(2, bool), stats=dict(batch.stats, funnel=funnel, message=""))
    lines = evaluation.summary_lines(evaluation.PipelineResult(None, batch, None, {}, None))
    assert any(line.startswith("accepted share of chains") and line.endswith(" 81.2%") for line in lines), lines
    assert any(line.startswith("dynamic share of tested") and line.endswith(" 92.3%") for line in lines), lines
    assert not any("(a)-(c)" in line for line in lines)  # no realisation ran: nothing beyond the check
    paper = dict(chains=15, stable=12, stable_pct=80.0, rounds=1.4)
    realised = dataclasses.replace(batch, realised={}, stats=dict(batch.stats, paper_check=paper))
    lines = evaluation.summary_lines(evaluation.PipelineResult(None, realised, None, {}, None))
    assert "(a)-(c) alone: 15 chains in 1.40 rounds, 80.0% of those realised force closed" in "\n".join(lines)


def test_experiment_lists_the_scripts_with_a_quick_size(capsys):
    """``fsjax experiment`` (or --list) names every experiment with its docstring's summary;
    the list is the set of scripts in experiments/ that have a --quick size."""
    assert main(["experiment"]) == 0
    listed = capsys.readouterr().out
    assert main(["experiment", "--list"]) == 0 and capsys.readouterr().out == listed
    assert set(cli.EXPERIMENTS) == {p.stem for p in EXPERIMENTS_FOLDER.glob("*.py") if "--quick" in p.read_text()}
    for name in cli.EXPERIMENTS:
        assert any(line.split()[:1] == [name] and len(line.split()) > 3 for line in listed.splitlines()), name
    assert "The paper's Fig. 6 on its six objects" in listed


def test_experiment_command_passes_its_arguments_through(monkeypatch, capsys):
    """--quick, --out and --seed are taken before or after NAME; the rest goes to the script in order."""
    commands = []
    ran = lambda command, env: commands.append(command) or types.SimpleNamespace(returncode=0)  # noqa: E731
    monkeypatch.setattr(subprocess, "run", ran)
    assert main(["experiment", "--seed", "3", "fig6", "--cases", "bunny:r1", "--quick", "--mu", "0.5", "1.0"]) == 0
    assert commands[0][1] == str(EXPERIMENTS_FOLDER / "fig6.py")
    assert commands[0][2:] == ["--quick", "--out", "out/experiments/fig6", "--seed", "3", "--cases", "bunny:r1",
                               "--mu", "0.5", "1.0"]
    assert main(["experiment", "search_experiments", "--out=/tmp/x", "--chains", "8"]) == 0
    assert commands[1][2:] == ["--out", "/tmp/x", "--chains", "8"]
    assert "running " + " ".join(commands[1][1:]) in capsys.readouterr().out


def test_experiment_runs_the_script(tmp_path, capfd):
    """The script runs in a fresh interpreter on this checkout's fsjax: here its --help, which
    imports it (and fsjax) and exits, so the test stays fast."""
    assert main(["experiment", "fig13", "--quick", "--out", str(tmp_path), "--help"]) == 0
    printed = capfd.readouterr().out
    assert "usage: fig13.py" in printed and "--chains" in printed


def test_experiment_errors_name_the_cause(tmp_path, capsys, monkeypatch):
    assert main(["experiment", "fig99"]) == 2
    err = capsys.readouterr().err
    assert "unknown experiment 'fig99'" in err and "fig6, fig9" in err
    monkeypatch.setattr(cli, "_checkout_root", lambda: tmp_path)  # an installed wheel: no experiments/ beside it
    assert main(["experiment", "fig6", "--quick"]) == 2
    assert main(["experiment", "--list"]) == 2
    err = capsys.readouterr().err
    assert err.count(f"no experiments/ folder in {tmp_path}") == 2 and "pip install -e ." in err

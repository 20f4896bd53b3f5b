"""The ``fsjax`` command line.

Every subcommand is a pair of functions: ``_add_<name>(subparsers)`` declares its arguments and
sets ``func`` to ``_run_<name>(args) -> int``.  To add one, write the pair and append the adder
to ``SUBCOMMANDS``; argparse stays here, library code gets plain values.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

__all__ = ["main"]


def _common_object_args(parser):
    parser.add_argument("--object", default="bunny",
                        help="bundled object (bunny, plane, waschmittel, cup, spoon, milk_box) "
                             "or a mesh/cloud file (.ply .obj .stl .off .npz)")
    parser.add_argument("--radius", default="r1",
                        help="fingertip radius: r1 (11.5 mm), r2 (26 mm) or metres")
    parser.add_argument("--lam", type=float, default=None,
                        help="λ of Eq. (2) (default: FingertipSettings().lam)")
    parser.add_argument("--num-points", type=int, default=None,
                        help="surface samples drawn from a mesh")
    parser.add_argument("--seed", type=int, default=0, help="sampling seed")
    parser.add_argument("--levels", type=int, default=4, help="hierarchy levels l")
    parser.add_argument("--top", type=int, default=20, help="top cells z_{l-1}")
    parser.add_argument("--eta", type=float, default=1.0, help="η of Eq. (4)")


def _units_and_hierarchy(args, out: Path, stem: str):
    """Loads the object, extracts the fingertip space, builds the hierarchy, draws Fig. 3."""
    from tqdm import tqdm

    from fsjax.fingertip import FingertipSettings, fingertip_space, resolve_radius
    from fsjax.hierarchy import build_hierarchy
    from fsjax.plotting import plot_fingertip_space
    from fsjax.pointcloud import DEFAULT_NUM_POINTS, load_object

    radius = args.radius
    try:
        radius = float(radius)
    except ValueError:
        pass
    radius = resolve_radius(radius)
    settings = FingertipSettings() if args.lam is None else FingertipSettings(lam=args.lam)
    times = {}
    with tqdm(total=4, desc=f"{args.object}", unit="stage", leave=False) as bar:
        t = time.perf_counter()
        bar.set_postfix_str("load")
        cloud = load_object(args.object, num_points=args.num_points or DEFAULT_NUM_POINTS,
                            seed=args.seed)
        times["load"] = time.perf_counter() - t
        bar.update()
        t = time.perf_counter()
        bar.set_postfix_str("fingertip space")
        space = fingertip_space(cloud, radius, settings)
        times["fingertip_space"] = time.perf_counter() - t
        bar.update()
        t = time.perf_counter()
        bar.set_postfix_str("hierarchy")
        hierarchy = build_hierarchy(space, levels=args.levels, top=args.top, eta=args.eta)
        packed = hierarchy.packed()
        times["hierarchy"] = time.perf_counter() - t
        bar.update()
        bar.set_postfix_str("figure")
        figure = out / f"{stem}.png"
        label = args.radius if isinstance(args.radius, str) else f"{radius:g}"
        plot_fingertip_space(space, hierarchy, figure, cloud=cloud,
                             title=f"{cloud.name}: fingertip space at r = {radius * 1e3:.1f} mm "
                                   f"({label}), lambda = {settings.lam:g}")
        bar.update()
    return cloud, space, hierarchy, packed, figure, times


def _print_summary(cloud, space, hierarchy, packed, figure, times):
    print(f"object      {cloud.name}: {len(cloud)} points, extent "
          f"{(cloud.points.max(0) - cloud.points.min(0)).max() * 1e3:.0f} mm")
    print(f"radius      {space.radius * 1e3:.1f} mm, lambda {space.settings.lam:g}")
    print(f"candidates  {len(space.cloud)} (subsampled at {space.settings.spacing:g} r)")
    print(f"units       {len(space)} kept, {int((~space.accepted).sum())} rejected")
    print(f"hierarchy   level sizes {hierarchy.level_sizes}, eta {hierarchy.eta:g}")
    print(f"packed      L={packed.num_levels}, Z={packed.positions.shape[1]}")
    if times:
        print("time        " + ", ".join(f"{k} {v:.2f} s" for k, v in times.items()))
    print(f"figure      {figure}")


def _add_units(subparsers):
    parser = subparsers.add_parser(
        "units", help="fingertip units of an object (Eq. 2), with a figure like Fig. 3/5")
    _common_object_args(parser)
    parser.add_argument("--out", default="out", help="folder for the figure")
    parser.set_defaults(func=_run_units)


def _run_units(args) -> int:
    out = Path(args.out)
    name = Path(args.object).stem
    stem = f"units_{name}_{args.radius}"
    results = _units_and_hierarchy(args, out, stem)
    _print_summary(*results)
    return 0




def _add_synthesize(subparsers):
    parser = subparsers.add_parser(
        "synthesize", help="synthesise precision grasps with multilevel refinement (Alg. 1)")
    _search_args(parser, chains=4096)
    parser.add_argument("--no-realise", action="store_true",
                        help="stop after synthesis (no realisation, no stability verdicts)")
    parser.add_argument("--grasps", type=int, default=None,
                        help="ask for N grasps that hold instead of a number of chains: blocks of "
                             "chains run until N are accepted (or --max-chains have run)")
    parser.add_argument("--max-chains", type=int, default=None,
                        help="with --grasps: the budget of chains (default 16 x N)")
    parser.add_argument("--block", type=int, default=None,
                        help="with --grasps: chains per block (default: from N, 64..4096)")
    parser.add_argument("--dynamic", action="store_true",
                        help="with --grasps: count only grasps that also pass the dynamic test")
    parser.add_argument("--optimise", action="store_true",
                        help="with --grasps: optimise the contacts of hypotheses whose plain closures "
                             "fail (Sec. IV-D) instead of restarting them; fewer rounds, fewer grasps/s")
    parser.set_defaults(func=_run_synthesize)


def _search_args(parser, chains: int):
    _common_object_args(parser)
    parser.add_argument("--chains", type=int, default=chains, help="parallel chains C")
    parser.add_argument("--rounds", type=int, default=None,
                        help="most runs of Alg. 1 per chain (default 10; with --grasps 1: fresh blocks replace restarts)")
    parser.add_argument("--zeta", type=float, default=None, help="ζ of Eq. (6)")
    parser.add_argument("--alpha", type=float, default=None, help="weight α of R in θ = Q - αR - βP")
    parser.add_argument("--beta", type=float, default=None,
                        help="weight β of the aligned hand's penetration P in θ (0: the paper's θ)")
    parser.add_argument("--threshold", type=float, default=None, help="largest accepted residual R")
    parser.add_argument("--mu", type=float, default=None,
                        help="friction coefficient μ (default: fsjax.search.DEFAULT_MU, 0.5)")
    parser.add_argument("--iters", type=int, default=100, help="maxIter of Alg. 1")
    parser.add_argument("--key", type=int, default=0, help="PRNG seed of the search")
    parser.add_argument("--out", default=None, help="folder to write the batch and figures to")
    parser.add_argument("--manifold-samples", type=int, default=None,
                        help="reachability manifold size (default: ReachabilitySettings)")


def _rounds(args, default: int) -> int:
    return default if args.rounds is None else args.rounds


def _search_params(args):
    from fsjax import search

    defaults = search.Params.default()
    return search.Params.default(
        zeta=float(defaults.zeta) if args.zeta is None else args.zeta,
        alpha=float(defaults.alpha) if args.alpha is None else args.alpha,
        residual_threshold=(float(defaults.residual_threshold) if args.threshold is None
                            else args.threshold),
        beta=float(defaults.beta) if args.beta is None else args.beta)


def _prepare_problem(args):
    from fsjax import search
    from fsjax.fingertip import FingertipSettings
    from fsjax.pointcloud import DEFAULT_NUM_POINTS, load_object

    radius = args.radius
    try:
        radius = float(radius)
    except ValueError:
        pass
    cloud = load_object(args.object, num_points=args.num_points or DEFAULT_NUM_POINTS, seed=args.seed)
    from fsjax.reachability import ReachabilitySettings

    settings = None if args.lam is None else FingertipSettings(lam=args.lam)
    manifold = None if args.manifold_samples is None else ReachabilitySettings(num_samples=args.manifold_samples)
    mu = search.DEFAULT_MU if args.mu is None else args.mu
    return cloud, search.prepare(cloud, radius=radius, levels=args.levels, top=args.top, eta=args.eta, mu=mu,
                                 fingertip_settings=settings, manifold_settings=manifold, progress=True)


def _print_search_summary(problem, batch, seconds):
    import numpy as np

    from fsjax.grasps import REASONS, Reason

    n = len(batch)
    acc = batch.accepted
    print(f"object       {problem.cloud.name}, r = {problem.radius * 1e3:.1f} mm, "
          f"{len(problem.space)} units, levels {problem.level_sizes}")
    print(f"chains       {n}, rounds run {batch.stats['rounds_run']}, "
          f"{batch.stats['evaluations_per_run']} θ evaluations per chain and run")
    print(f"accepted     {int(acc.sum())} / {n} ({100.0 * acc.mean():.1f}%)")
    if acc.any():
        print(f"rounds       {batch.rounds[acc].mean():.2f} per accepted grasp (Fig. 6's Rounds)")
        print(f"quality      Q median {np.median(batch.quality[acc]):.4f}, "
              f"max {batch.quality[acc].max():.4f} (exact L1)")
        print(f"residual     R median {np.median(batch.residual[acc]):.4f} (exact, Eq. 5)")
    else:
        print("none found   no chain passed the final check")
    for code, count in zip(*np.unique(batch.reason[~acc], return_counts=True)):
        print(f"rejected     {count} x {REASONS[Reason(int(code))]}")
    print(f"time         search {batch.stats['time_search']:.2f} s, final check "
          f"{batch.stats['time_check']:.2f} s, total {seconds:.2f} s")


def _run_synthesize(args) -> int:
    import jax

    from fsjax import search

    if args.chains < 1:  # before the (slow) preparation
        raise ValueError(f"num_chains must be >= 1, got {args.chains}")
    if args.grasps is not None:
        if args.no_realise:
            raise ValueError("--grasps counts realised grasps: it cannot be combined with --no-realise")
        if args.grasps < 1:
            raise ValueError(f"--grasps must be >= 1, got {args.grasps}")
        return _run_grasps(args, Path(args.out or "out/synthesize"))
    if not args.no_realise:
        return _run_pipeline(args, Path(args.out or "out/synthesize"))
    _, problem = _prepare_problem(args)
    params = _search_params(args)
    settings = search.SearchSettings(max_iter=args.iters)
    t0 = time.perf_counter()
    batch = search.synthesize(problem, jax.random.PRNGKey(args.key), args.chains, params, settings,
                              max_rounds=_rounds(args, 10), progress=True)
    _print_search_summary(problem, batch, time.perf_counter() - t0)
    if args.out:
        path = batch.save(Path(args.out))
        print(f"wrote        {path}")
    return 0 if batch.accepted.any() else 1


def _no_units(args, out: Path, error, chains: int) -> int:
    """An object without fingertip units: the verdict printed and a saved batch that names it."""
    from fsjax import search
    from fsjax.grasps import GraspBatch, Reason

    mu = search.DEFAULT_MU if args.mu is None else args.mu
    batch = GraspBatch.unrun(chains, 3, 4, Reason.NO_UNITS, object_name=str(args.object), mu=mu, message=str(error))
    print(f"none found   {error}")
    print(f"wrote        {batch.save(out / 'grasps')}")
    return 1


def _since_start() -> float:
    """Seconds since this process started (from /proc on Linux, else since fsjax.cli loaded)."""
    try:
        start_ticks = float(Path("/proc/self/stat").read_text().rsplit(")", 1)[1].split()[19])
        uptime = float(Path("/proc/uptime").read_text().split()[0])
        return uptime - start_ticks / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError, AttributeError):
        return time.perf_counter() - _LOADED


_LOADED = time.perf_counter()


def _run_grasps(args, out: Path) -> int:
    """``synthesize --grasps N``: blocks of chains until N grasps hold; their funnel and rate."""
    return _grasps(args, out)[0]


def _grasps(args, out: Path):
    """Blocks of chains until ``args.grasps`` grasps hold: prints the funnel, the time to the
    first grasp and the rate, saves the batch; returns (exit status, result or None)."""
    import jax
    import numpy as np

    from fsjax import dynamic, evaluation, realisation, search
    from fsjax.fingertip import NoUnitsError

    out.mkdir(parents=True, exist_ok=True)
    try:
        _, problem = _prepare_problem(args)
    except NoUnitsError as error:
        return _no_units(args, out, error, 0), None
    first = {}

    def on_grasps(grasps, seconds):  # printed when it happens: the time a user waits for a grasp
        if not first:
            first.update(synthesis=seconds, command=_since_start())
            print(f"first grasp  holds, {seconds:.1f} s into synthesis, {first['command']:.1f} s after the "
                  f"command started", flush=True)

    result = evaluation.synthesize_grasps(
        problem, jax.random.PRNGKey(args.key), args.grasps, dynamic=args.dynamic, block=args.block,
        max_chains=args.max_chains, params=_search_params(args), settings=search.SearchSettings(max_iter=args.iters),
        max_rounds=_rounds(args, 1), progress=True, on_grasps=on_grasps,
        realisation_settings=realisation.RealisationSettings() if args.optimise else realisation.THROUGHPUT_SETTINGS)
    batch, st = result.batch, result.batch.stats
    if st["found"] and not args.dynamic:  # the returned grasps' dynamic verdicts, for the summary
        ds = dynamic.DynamicScene.build(result.realiser)
        batch = dynamic.dynamic_test(batch, result.realiser, ds, use_mjx=jax.default_backend() != "cpu")
        st["funnel"]["dynamic"] = int(np.sum(batch.realised["dynamic_stable"]))  # of those returned
        st["funnel"]["dynamic_tested"] = len(batch)
    print()
    for line in evaluation.summary_lines(dataclasses.replace(result, batch=batch)):
        print(line)
    print(f"grasps       {st['found']} of {st['requested']} found, {st['chains_run']} chains in blocks of "
          f"{st['block']}, {st['seconds']:.1f} s, {st['grasps_per_s']:.2f} grasps/s")
    if first:
        print(f"first grasp  after {first['synthesis']:.1f} s of synthesis, {first['command']:.1f} s after the "
              f"command started")
    if st["message"]:
        print(f"none found   {st['message']}" if not st["found"] else f"short        {st['message']}")
    print(f"wrote        {batch.save(out / 'grasps')}")
    return (0 if st["found"] == st["requested"] else 1), dataclasses.replace(result, batch=batch)


def _add_demo(subparsers):
    parser = subparsers.add_parser(
        "demo", help="the main job: grasps that hold (the dynamic test too) on an object, with pictures")
    _search_args(parser, chains=64)
    parser.add_argument("--grasps", type=int, default=10, help="grasps that hold to ask for")
    parser.add_argument("--block", type=int, default=None, help="chains per block (default: from N, 64..4096)")
    parser.set_defaults(func=_run_demo, out="out/demo")


def _run_demo(args) -> int:
    """``fsjax synthesize --grasps N --dynamic`` on the object, then Fig. 3's picture of its
    fingertip space and hierarchy and one of the best grasps with the hand."""
    from fsjax.plotting import plot_fingertip_space

    out = Path(args.out or "out/demo")
    args.dynamic, args.max_chains, args.optimise = True, None, False
    status, result = _grasps(args, out)
    if result is None:
        return status
    problem = result.problem
    space, hierarchy, cloud = problem.space, problem.hierarchy, problem.cloud
    figure = out / f"fingertip_space_{Path(args.object).stem}.png"
    plot_fingertip_space(space, hierarchy, figure, cloud=cloud,
                         title=f"{cloud.name}: fingertip space at r = {space.radius * 1e3:.1f} mm "
                               f"({args.radius}), lambda = {space.settings.lam:g}")
    print()
    _print_summary(cloud, space, hierarchy, hierarchy.packed(), figure, {})
    _grasps_figure(result, out)
    return status


def _grasps_figure(result, out: Path) -> None:
    """The best three accepted grasps by realised Q (those that held the dynamic test first),
    the hand drawn, realised against planned contacts."""
    import numpy as np

    from fsjax.plotting import plot_grasps

    batch, problem = result.batch, result.problem
    r = batch.realised
    if r is None or not batch.accepted.any():
        return
    good = np.flatnonzero(batch.accepted)
    held = np.asarray(r.get("dynamic_stable", np.zeros(len(batch), bool)))
    best = good[np.lexsort((-np.asarray(r["quality"])[good], ~held[good]))][:3]
    grasps = [dict(hand_rot=r["hand_rot"][i], hand_pos=r["hand_pos"][i], hand_qpos=r["hand_qpos"][i],
                   planned=batch.positions[i], realised=r["contacts"][i]) for i in best]
    titles = [f"Q planned {batch.quality[i]:.3f}, realised {r['quality'][i]:.3f}"
              + (", held the dynamic test" if held[i] else ", dropped in the dynamic test")
              for i in best]
    fig = plot_grasps(problem.cloud, result.realiser, grasps, out / "best_grasps.png", titles=titles,
                      suptitle=f"{problem.cloud.name}: realised grasps (r = {problem.radius * 1e3:.1f} mm)")
    print(f"figure       {fig}")


def _run_pipeline(args, out: Path) -> int:
    """Synthesis with realisation, the verdicts; the funnel, a picture and the saved batch.

    An object the hand cannot grasp (no fingertip units, too large or too small) still ends
    with the funnel printed and a saved batch whose reason names the cause (exit status 1).
    """
    import jax

    from fsjax import evaluation, search
    from fsjax.fingertip import NoUnitsError

    params = _search_params(args)
    settings = search.SearchSettings(max_iter=args.iters)
    out.mkdir(parents=True, exist_ok=True)
    try:
        cloud, problem = _prepare_problem(args)
    except NoUnitsError as error:
        return _no_units(args, out, error, args.chains)
    t0 = time.perf_counter()
    result = evaluation.run_pipeline(problem, jax.random.PRNGKey(args.key), args.chains, params=params,
                                     settings=settings, max_rounds=_rounds(args, 10), progress=True)
    batch = result.batch
    if batch.stats.get("rounds_run"):
        _print_search_summary(problem, batch, time.perf_counter() - t0)
    print()
    for line in evaluation.summary_lines(result):
        print(line)
    path = batch.save(out / "grasps")
    print(f"wrote        {path}")
    _grasps_figure(result, out)
    return 0 if batch.accepted.any() else 1


def _add_bench(subparsers):
    parser = subparsers.add_parser(
        "bench", help="end to end: grasps that hold per second (search, realisation, verdicts)")
    parser.add_argument("--cases", default=None, help="object:radius,... (default: bunny:r1,bunny:r2)")
    parser.add_argument("--grasps", type=int, default=None, help="grasps asked for per case (default 1000)")
    parser.add_argument("--block", type=int, default=None, help="chains per block")
    parser.add_argument("--iters", type=int, default=None, help="maxIter of Alg. 1")
    parser.add_argument("--mu", type=float, default=None, help="friction coefficient (default 0.5)")
    parser.add_argument("--manifold-samples", type=int, default=None, help="a smaller manifold (tests)")
    parser.add_argument("--quick", action="store_true", help="CPU sizes: the bunny at r1, 100 grasps")
    parser.add_argument("--out", default="experiments/results", help="folder for e2e_<platform>.json/.png")
    parser.set_defaults(func=_run_bench)


def _run_bench(args) -> int:
    from fsjax import bench

    s = bench.QUICK if args.quick else bench.BenchSettings()
    changes = dict(num_grasps=args.grasps, block=args.block, max_iter=args.iters, mu=args.mu,
                   manifold_samples=args.manifold_samples)
    s = dataclasses.replace(s, **{k: v for k, v in changes.items() if v is not None})
    if args.cases:
        s = dataclasses.replace(s, cases=tuple(tuple(c.split(":")) for c in args.cases.split(",")))
    if s.num_grasps < 1:
        raise ValueError(f"--grasps must be >= 1, got {s.num_grasps}")
    print(f"{'object':<12} {'r':<3} {'accepted/s':>9} {'held/s':>9}")
    bench.run(s, Path(args.out))
    return 0


# The scripts of the repository's experiments/ that ``fsjax experiment`` runs: those with CPU
# sizes behind --quick; each also takes --out and --seed.
EXPERIMENTS = ("fig6", "fig9", "fig11", "fig12", "fig13", "search_experiments", "sweeps", "numpy_pipeline",
               "scaling", "quality_accuracy", "manifold_size", "collision_models", "bench_hierarchy",
               "bench_quality", "bench_reachability", "bench_realisation", "bench_search")


def _add_experiment(subparsers):
    parser = subparsers.add_parser(
        "experiment", help="run one of the repository's experiment scripts (experiments/NAME.py)",
        usage="fsjax experiment [-h] [--list] [NAME] [--quick] [--out DIR] [--seed S] [ARGS ...]",
        description="Runs experiments/NAME.py of the checkout fsjax was imported from; the arguments "
                    "after NAME that are not --quick, --out or --seed go to the script "
                    "(`fsjax experiment NAME --help` prints its own).")
    parser.add_argument("name", nargs="?", metavar="NAME", help="the experiment (none: list them)")
    parser.add_argument("--list", action="store_true", help="list the experiments with a line on each")
    parser.add_argument("--quick", action="store_true", help="the script's small CPU sizes")
    parser.add_argument("--out", default=None, help="folder for its results (default out/experiments/NAME)")
    parser.add_argument("--seed", type=int, default=None, help="the script's seed (default: its own)")
    parser.add_argument("extra", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    parser.set_defaults(func=_run_experiment)


def _checkout_root() -> Path:
    import fsjax

    return Path(fsjax.__file__).resolve().parents[1]


def _experiments_folder() -> Path:
    """experiments/ beside the imported package, or a ValueError that says why there is none."""
    root = _checkout_root()
    folder = root / "experiments"
    if not folder.is_dir():
        raise ValueError(f"no experiments/ folder in {root}: the experiment scripts come with the repository, "
                         "not with the installed package; clone it and install it editable (pip install -e .)")
    return folder


def _experiment_script(name: str) -> Path:
    folder = _experiments_folder()
    if name not in EXPERIMENTS:
        raise ValueError(f"unknown experiment {name!r}; the experiments are: {', '.join(EXPERIMENTS)} "
                         f"(the other scripts in {folder} run as python experiments/<script>.py)")
    script = folder / f"{name}.py"
    if not script.is_file():
        raise ValueError(f"experiment {name!r} has no script {script}")
    return script


def _experiment_summary(script: Path) -> str:
    """The first paragraph of the script's docstring, on one line (read, not imported)."""
    import ast

    doc = ast.get_docstring(ast.parse(script.read_text())) or ""
    return " ".join(doc.split("\n\n")[0].split())


def _experiment_command(args) -> list[str]:
    """The script's command line: its path, --quick, --out and --seed, then the rest in order."""
    own = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    own.add_argument("--quick", action="store_true")
    own.add_argument("--out", default=None)
    own.add_argument("--seed", type=int, default=None)
    after, rest = own.parse_known_args(args.extra)  # given after NAME, where argparse leaves them
    quick = args.quick or after.quick
    out = after.out or args.out or str(Path("out") / "experiments" / args.name)
    seed = after.seed if after.seed is not None else args.seed
    command = [sys.executable, str(_experiment_script(args.name))] + ["--quick"] * quick + ["--out", out]
    return command + (["--seed", str(seed)] if seed is not None else []) + rest


def _run_experiment(args) -> int:
    import os
    import subprocess

    if args.list or args.name is None:
        folder = _experiments_folder()
        width = max(map(len, EXPERIMENTS))
        for name in EXPERIMENTS:
            script = folder / f"{name}.py"
            line = _experiment_summary(script) if script.is_file() else "(no script)"
            print(f"{name:<{width}}  {line}")
        print("\nfsjax experiment NAME [--quick] [--out DIR] [--seed S] [its own arguments]; NAME --help for them")
        return 0
    command = _experiment_command(args)
    env = dict(os.environ)
    # the script imports the fsjax of this checkout, the one that found it
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(_checkout_root()), env.get("PYTHONPATH")) if p)
    print("running " + " ".join(command[1:]), flush=True)
    return subprocess.run(command, env=env).returncode


SUBCOMMANDS = [_add_units, _add_demo, _add_synthesize, _add_bench, _add_experiment]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="fsjax", description="Hierarchical Fingertip Space precision grasp synthesis")
    subparsers = parser.add_subparsers(dest="command", required=True)
    for add in SUBCOMMANDS:
        add(subparsers)
    return parser


def main(argv=None) -> int:
    """Entry point of the ``fsjax`` script; returns the exit status."""
    args = build_parser().parse_args(argv)
    from fsjax._cache import enable_compilation_cache

    enable_compilation_cache()
    try:
        return int(args.func(args) or 0)
    except ValueError as error:
        print(f"fsjax {args.command}: error: {error}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())

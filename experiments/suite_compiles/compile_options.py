"""Compile time of the search kernel at the tests' shapes under XLA compiler options.

run_chains (bunny r2, the 20,000-sample test manifold, 16 chains, test_search's settings) is
traced and lowered once, then compiled with XLA's default options, with the conftest's
(backend optimisation level 0, LLVM's expensive passes off), and with the conftest's plus each
NAME=VALUE given; the persistent compilation cache is off, so every compile is real.

    JAX_PLATFORMS=cpu python experiments/suite_compiles/compile_options.py xla_cpu_opt_preset=1
"""

import argparse
import time

import jax

from fsjax import reachability, search

CONFTEST = {"xla_backend_optimization_level": 0, "xla_llvm_disable_expensive_passes": True}


def _value(text):
    if text in ("true", "false"):
        return text == "true"
    try:
        return int(text)
    except ValueError:
        return text


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("options", nargs="*", metavar="NAME=VALUE")
    args = ap.parse_args(argv)
    jax.config.update("jax_enable_compilation_cache", False)
    settings = search.SearchSettings(max_iter=12, max_children=16, trace=True)  # test_search's
    problem = search.prepare("bunny", radius="r2",
                             manifold_settings=reachability.ReachabilitySettings(num_samples=20_000))
    keys = jax.random.split(jax.random.PRNGKey(0), 16)
    params = search.Params.default(zeta=0.01)
    t = time.perf_counter()
    lowered = jax.jit(search.run_chains, static_argnames=("settings", "num_fingers")).lower(
        keys, problem.data, params, settings, problem.num_fingers)
    print(f"trace and lower: {time.perf_counter() - t:.1f} s", flush=True)
    sets = {"default": {}, "conftest": CONFTEST}
    for item in args.options:
        name, value = item.split("=", 1)
        sets[item] = dict(CONFTEST, **{name: _value(value)})
    for label, options in sets.items():
        t = time.perf_counter()
        try:
            compiled = lowered.compile(compiler_options=options)
        except Exception as e:  # an option this XLA does not know: say so, go on
            print(f"{label}: not accepted: {str(e)[:160]}", flush=True)
            continue
        dt = time.perf_counter() - t
        t = time.perf_counter()
        jax.block_until_ready(compiled(keys, problem.data, params))
        print(f"{label}: compile {dt:.1f} s, run {time.perf_counter() - t:.2f} s", flush=True)


if __name__ == "__main__":
    main()

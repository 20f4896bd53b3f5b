"""A pytest plugin that logs every call of ``quality.l1_quality``'s compiled kernel: the test,
the process, the padded batch shape, E and the settings (JSON lines), to count the batch sizes
the suite compiles it at (``quality_blocks.py`` replays them):

    PYTHONPATH=experiments/suite_compiles QUALITY_CALLS_LOG=/tmp/quality_calls.jsonl \
        make test PYTEST_ARGS='-p quality_calls'
"""

import json
import os

_test = {"id": None}


def pytest_runtest_setup(item):
    _test["id"] = item.nodeid


def pytest_runtest_call(item):
    _test["id"] = item.nodeid


def pytest_configure(config):
    import fsjax.quality as Q

    kernel = Q._l1_quality_jit
    out = open(os.environ.get("QUALITY_CALLS_LOG", "quality_calls.jsonl"), "a")

    class Logged:
        def __getattr__(self, name):
            return getattr(kernel, name)

        def __call__(self, p, n, **kw):
            out.write(json.dumps(dict(id=_test["id"], pid=os.getpid(), shape=list(p.shape),
                                      num_edges=kw.get("num_edges"), settings=repr(kw.get("settings")))) + "\n")
            out.flush()
            return kernel(p, n, **kw)

    Q._l1_quality_jit = Logged()

"""A pytest plugin that logs every test phase's end time, duration and xdist worker (JSON lines),
to see which files each worker took and when:

    PYTHONPATH=experiments/suite_compiles TIMELINE_LOG=/tmp/timeline.jsonl \
        make test PYTEST_ARGS='-p timeline'
"""

import json
import os
import time

_out = None


def pytest_runtest_logreport(report):
    global _out
    if _out is None:
        _out = open(os.environ.get("TIMELINE_LOG", "timeline.jsonl"), "a")
    _out.write(json.dumps(dict(worker=os.environ.get("PYTEST_XDIST_WORKER", "main"), id=report.nodeid,
                               when=report.when, duration=report.duration, end=time.time(),
                               pid=os.getpid())) + "\n")
    _out.flush()

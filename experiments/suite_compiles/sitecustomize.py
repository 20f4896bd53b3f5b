"""JAX's compile log of every process of a test run, one file per process, each line naming the
test that was running (``PYTEST_CURRENT_TEST``, which the sharding job's subprocess inherits).

    mkdir -p /tmp/comp && JAX_LOG_COMPILES=1 SUITE_COMPILE_LOG=/tmp/comp \\
      PYTHONPATH=experiments/suite_compiles make test PYTEST_ARGS="-v --durations=0 -p no:logging" > LOG
    python experiments/suite_compiles/summarise.py /tmp/comp LOG
"""

import logging
import os

_folder = os.environ.get("SUITE_COMPILE_LOG")
if _folder:
    class _Test(logging.Filter):
        def filter(self, record):
            record.test = os.environ.get("PYTEST_CURRENT_TEST", "-")
            return True

    _handler = logging.FileHandler(os.path.join(_folder, f"{os.getpid()}.log"))
    _handler.addFilter(_Test())
    _handler.setFormatter(logging.Formatter("%(created).2f|%(test)s|%(message)s"))
    logging.getLogger("jax").addHandler(_handler)

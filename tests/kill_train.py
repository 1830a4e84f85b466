"""train.py's main, killed (SIGKILL, as by `kill -9`) at a named point, for the kill tests.

KILL_AT=manifest:N python tests/kill_train.py ARGS   # inside checkpoint save N, before its
                                                     # manifest (best/'s saves not counted)
KILL_AT=csv:N python tests/kill_train.py ARGS        # at metrics.csv write N (after a save)
"""

import os
import pathlib
import signal
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))

import train  # noqa: E402
from mjx_clutter import checkpoint as ckpt  # noqa: E402

point, _, nth = os.environ.get("KILL_AT", ":0").partition(":")
calls = {"n": 0}


def killing(orig, counts=lambda *a: True):
    def f(*a, **kw):
        calls["n"] += counts(*a)
        if calls["n"] == int(nth):
            os.kill(os.getpid(), signal.SIGKILL)
        return orig(*a, **kw)

    return f


if point == "manifest":
    best = os.sep + ckpt.BEST_DIR + os.sep
    ckpt.write_manifest = killing(ckpt.write_manifest, lambda step_dir: best not in step_dir)
elif point == "csv":
    train._write_csv = killing(train._write_csv)
sys.exit(train.main(sys.argv[1:]))

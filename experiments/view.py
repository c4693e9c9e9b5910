"""``cbfrrt view RUN_DIR``: open a run's ``recording.rrd`` in the Rerun viewer.

The viewer is the ``rerun`` binary that ``rerun-sdk`` installs beside the Python
interpreter; the recording carries its own layout (``cbfrrt.experiments.mobile.recording``).  The
command waits until the viewer window is closed.

Exit codes: 0 the viewer ran and closed; 2 no recording at ``RUN_DIR`` (bad input);
4 (:data:`EXIT_NO_DISPLAY`) no display to open a window on (Linux without ``DISPLAY``
or ``WAYLAND_DISPLAY``), one line on stderr, nothing started; 1 the viewer could not be
found or exited with an error (its last message is printed).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

from cbfrrt.experiments.errors import EXIT_FAILED, InputError, RunFailed
from cbfrrt.sim.gl import has_display

EXIT_NO_DISPLAY = 4


def viewer_binary() -> str | None:
    """The ``rerun`` executable of this environment (else the first on ``PATH``)."""
    names = ("rerun.exe", "rerun") if sys.platform.startswith("win") else ("rerun",)
    for name in names:
        cand = Path(sys.executable).parent / name
        if cand.is_file() and os.access(cand, os.X_OK):
            return str(cand)
    return shutil.which("rerun")


def recording_path(run_dir: str | os.PathLike) -> Path:
    """``RUN_DIR/recording.rrd`` (or ``RUN_DIR`` itself when it is an ``.rrd`` file)."""
    path = Path(run_dir)
    rrd = path if path.suffix == ".rrd" else path / "recording.rrd"
    if not rrd.is_file():
        if not path.exists():
            raise InputError(f"{path}: no such run folder")
        raise InputError(f"{path}: no recording.rrd in it (was the run made with "
                         "--no-recording?)")
    return rrd


def cmd_view(args) -> int:
    rrd = recording_path(args.run_dir)
    if not has_display():
        print(f"cbfrrt: no display (DISPLAY and WAYLAND_DISPLAY are unset), so the Rerun viewer "
              f"cannot open; copy {rrd} to a machine with a display and run `rerun {rrd.name}`",
              file=sys.stderr)
        return EXIT_NO_DISPLAY
    exe = viewer_binary()
    if exe is None:
        raise RunFailed("the Rerun viewer (`rerun`, installed with rerun-sdk) was not found")
    # The viewer's log goes to a file, not a pipe (a long session would fill a pipe).
    # UTF-8 whatever the locale (LC_ALL=C): the log is the viewer's, not ours to fail on.
    with tempfile.TemporaryFile(mode="w+", encoding="utf-8", errors="replace") as log:
        code = subprocess.run([exe, str(rrd)], stdout=subprocess.DEVNULL, stderr=log).returncode
        if code == 0:
            return 0
        log.seek(0)
        lines = [ln.strip() for ln in log.read().splitlines() if ln.strip()]
    last = f": {lines[-1]}" if lines else ""
    print(f"cbfrrt: error: the Rerun viewer exited with code {code}{last}", file=sys.stderr)
    return EXIT_FAILED

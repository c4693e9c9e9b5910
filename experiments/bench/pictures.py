"""``cbfrrt bench pictures``: regenerate the README's pictures of the outputs
(``docs/outputs/*.png``).

It runs ``four-robots-moving`` and ``two-link-arm``
(seed 0, video on) in a temporary folder and writes, for each, the figure
(``plot.png``), one video frame and a screenshot of the Rerun viewer opened on the
recording with its layout (``rerun --screenshot-to``).  The screenshots need a display:
without one the script starts a virtual one (``Xvfb``, e.g. ``apt-get install xvfb
mesa-vulkan-drivers``; the viewer then renders with Mesa's software Vulkan), larger than
the window so that the pointer, at the screen's centre, hovers over nothing; without
``Xvfb`` the screenshots are skipped with a message.  The images are shrunk and stored
with a 256-colour palette to keep them small.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RUNS = {"mobile": ("four-robots-moving", 15.0), "arm": ("two-link-arm", 8.0)}  # video still at [s]


def _save(img, path: Path, width: int) -> None:
    from PIL import Image

    img = img.convert("RGB")
    if img.width > width:
        img = img.resize((width, round(img.height * width / img.width)), Image.LANCZOS)
    img.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(path, optimize=True)
    print(f"wrote {path} ({path.stat().st_size // 1024} KiB)")


def _video_frame(video: Path, t: float):
    import imageio.v2 as imageio
    from PIL import Image

    reader = imageio.get_reader(video, format="FFMPEG")
    try:
        fps = reader.get_meta_data()["fps"]
        last = None
        for k, frame in enumerate(reader):
            last = frame
            if k >= round(t * fps):
                break
    finally:
        reader.close()
    return Image.fromarray(last)


@contextlib.contextmanager
def _display():
    """Environment with a display for the viewer (a virtual one if need be), else None."""
    from experiments.view import has_display

    if has_display():
        yield dict(os.environ)
        return
    xvfb = shutil.which("Xvfb")
    if xvfb is None:
        yield None
        return
    n = next(k for k in range(90, 200) if not Path(f"/tmp/.X11-unix/X{k}").exists())
    proc = subprocess.Popen([xvfb, f":{n}", "-screen", "0", "5400x3600x24", "-nolisten", "tcp"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(2.0)
        yield {**os.environ, "DISPLAY": f":{n}"}
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def _screenshot(rrd: Path, out: Path, env) -> bool:
    from PIL import Image

    from experiments.view import viewer_binary

    if env is None:
        print(f"skipped {out.name}: no display and no Xvfb", file=sys.stderr)
        return False
    shot = out.with_suffix(".full.png")
    subprocess.run([viewer_binary(), str(rrd), "--window-size", "1280x800",
                    "--screenshot-to", str(shot)], check=True, timeout=300, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _save(Image.open(shot), out, 1280)
    finally:
        shot.unlink(missing_ok=True)
    return True


def run(args) -> int:
    """Run both scenarios into a temporary folder; the pictures into ``args.out``."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    from PIL import Image

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp, _display() as env:
        for kind, (name, t_still) in RUNS.items():
            folder = Path(tmp) / name
            code = subprocess.run([sys.executable, "-m", "experiments.cli", "run", name,
                                   "--seed", "0", "--out", str(folder), "-q"]).returncode
            if code != 0:
                print(f"cbfrrt run {name} exited with {code}", file=sys.stderr)
                return code
            _save(Image.open(folder / "plot.png"), out / f"{kind}-plot.png", 720)
            _save(_video_frame(folder / "video.mp4", t_still), out / f"{kind}-video.png", 640)
            _screenshot(folder / "recording.rrd", out / f"{kind}-rerun.png", env)
    return 0

"""``cbfrrt bench pictures``: regenerate the pictures of the outputs in docs/outputs.md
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

Only pictures it wrote are replaced: :data:`MARKER` in the folder lists each picture's
SHA-256, and a picture there that is not listed (the user's, or changed since) is bad
input (exit 2) before any work. Every file is written atomically (temporary + rename).
"""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import os
import shutil
import stat
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from cbfrrt.experiments.errors import InputError
from cbfrrt.experiments.outputs import (
    check_name_encodable,
    check_parent,
    check_writable_folder,
    write_bytes_atomic,
)

RUNS = {"mobile": ("four-robots-moving", 15.0), "arm": ("two-link-arm", 8.0)}  # video still at [s]
MARKER = ".cbfrrt-pictures.json"
MARKER_KEY = "cbfrrt_pictures"
PICTURES = [f"{kind}-{what}.png" for kind in RUNS for what in ("plot", "video", "rerun")]


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def read_marker(out: Path) -> dict[str, list[str]] | None:
    """{picture: SHA-256 values it may have} from the folder's marker; {} when there is
    none; None when the marker is not one cbfrrt wrote (a link, not JSON, other keys)."""
    path = out / MARKER
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return {}
    except OSError:
        return None
    if not stat.S_ISREG(st.st_mode) or st.st_size > 1 << 20:
        return None
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except (OSError, ValueError, RecursionError):
        return None
    if not isinstance(data, dict) or data.get(MARKER_KEY) != 1:
        return None
    files = data.get("files")
    if not isinstance(files, dict) or not all(
            isinstance(k, str) and isinstance(v, list) and all(isinstance(h, str) for h in v)
            for k, v in files.items()):
        return None
    return files


def _write_marker(out: Path, known: dict[str, list[str]]) -> None:
    text = json.dumps({MARKER_KEY: 1, "files": dict(sorted(known.items()))}, indent=1)
    write_bytes_atomic(out / MARKER, (text + "\n").encode("utf-8"))


def _check_picture(out: Path, name: str, known: dict[str, list[str]]) -> None:
    """The picture ``name`` in ``out`` is absent, or a regular file cbfrrt wrote there."""
    path = out / name
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    ours = False
    if stat.S_ISREG(st.st_mode):
        try:
            ours = _sha256(path.read_bytes()) in known.get(name, [])
        except OSError:
            ours = False
    if not ours:
        raise InputError(f"--out {out}: {name} was not written by cbfrrt bench pictures (or "
                         "was changed since); cbfrrt does not replace it: move it or give "
                         "another --out")


def check_pictures_folder(out: Path) -> dict[str, list[str]]:
    """Checked before any work: ``out`` is a new folder or a real one whose pictures are
    all cbfrrt's (its marker's); returns the marker's content."""
    text = os.fspath(out)
    if not text.strip():
        raise InputError("--out: empty path")
    check_name_encodable(text, "--out")
    if not os.path.lexists(out):
        check_parent(out, f"--out {text}")
        return {}
    if out.is_symlink() or not out.is_dir():
        raise InputError(f"--out {text}: exists and is not a folder (or is a link); give "
                         "another --out")
    known = read_marker(out)
    if known is None:
        raise InputError(f"--out {text}: its {MARKER} was not written by cbfrrt; move it or "
                         "give another --out")
    for name in PICTURES:
        _check_picture(out, name, known)
    check_writable_folder(out, f"--out {text}")
    return known


def save_picture(img, path: Path, width: int, known: dict[str, list[str]]) -> None:
    """Write ``img`` shrunk to ``width`` with 256 colours at ``path``, atomically, if the
    file there is absent or ours; the marker lists the new file before it appears."""
    from PIL import Image

    img = img.convert("RGB")
    if img.width > width:
        img = img.resize((width, round(img.height * width / img.width)), Image.LANCZOS)
    buf = io.BytesIO()
    img.quantize(colors=256, method=Image.Quantize.MEDIANCUT).save(buf, format="PNG",
                                                                     optimize=True)
    data = buf.getvalue()
    out, name = path.parent, path.name
    _check_picture(out, name, known)  # it may have changed during the runs
    known[name] = [*known.get(name, []), _sha256(data)]
    _write_marker(out, known)  # old and new both listed: a kill in between leaves it ours
    write_bytes_atomic(path, data)
    known[name] = [_sha256(data)]
    _write_marker(out, known)
    print(f"wrote {path} ({len(data) // 1024} KiB)")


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
    from cbfrrt.experiments.view import has_display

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


def _screenshot(rrd: Path, out: Path, env, known: dict[str, list[str]]) -> bool:
    from PIL import Image

    from cbfrrt.experiments.view import viewer_binary

    if env is None:
        print(f"skipped {out.name}: no display and no Xvfb", file=sys.stderr)
        return False
    shot = rrd.with_name(out.stem + ".full.png")  # beside the recording, in the temporary folder
    subprocess.run([viewer_binary(), str(rrd), "--window-size", "1280x800",
                    "--screenshot-to", str(shot)], check=True, timeout=300, env=env,
                   stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        with Image.open(shot) as img:
            save_picture(img, out, 1280, known)
    finally:
        shot.unlink(missing_ok=True)
    return True


def run(args) -> int:
    """Run both scenarios into a temporary folder; the pictures into ``args.out``."""
    from PIL import Image

    out = Path(args.out)
    known = check_pictures_folder(out)
    out.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp, _display() as env:
        for kind, (name, t_still) in RUNS.items():
            folder = Path(tmp) / name
            code = subprocess.run([sys.executable, "-m", "cbfrrt.experiments.cli", "run", name,
                                   "--seed", "0", "--out", str(folder), "-q"]).returncode
            if code != 0:
                print(f"cbfrrt run {name} exited with {code}", file=sys.stderr)
                return code
            with Image.open(folder / "plot.png") as img:
                save_picture(img, out / f"{kind}-plot.png", 720, known)
            save_picture(_video_frame(folder / "video.mp4", t_still), out / f"{kind}-video.png", 640,
                  known)
            _screenshot(folder / "recording.rrd", out / f"{kind}-rerun.png", env, known)
    return 0

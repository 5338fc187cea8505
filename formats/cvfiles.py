"""OpenCV file access by any path the operating system allows, including names that are not UTF-8.

OpenCV's Python binding turns a str path into UTF-8 before its C++ code sees it; a path holding bytes
that are not UTF-8 (a folder copied from a Latin-1 server, which Python hands over as surrogate escapes)
crashes the whole process with a segmentation fault (measured with opencv-python 5.1: VideoCapture and
imread alike). Every OpenCV open goes through here instead:

- images are read by Python and decoded from memory (`read_image`), so OpenCV never sees the name;
- a video whose name is not UTF-8 is opened through a symbolic link with an ASCII name (and the
  file's own suffix, which OpenCV's writer picks the container by) in a fresh temporary folder; FFmpeg
  holds its own descriptor once open, so the link is removed at once. Such names arise only on POSIX
  systems (Windows names are Unicode), where symbolic links exist.

Must never hand OpenCV a path it cannot encode.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable

import cv2
import numpy as np

from common.errors import FacecapError


class PathNotOpenable(FacecapError):
    """A path OpenCV cannot be given: not UTF-8 and no file there to link to."""


def is_utf8(path) -> bool:
    """True when the path's bytes are valid UTF-8, i.e. OpenCV's binding can take it as it is."""
    try:
        os.fsencode(path).decode("utf-8")
    except UnicodeDecodeError:
        return False
    return True


def printable(path) -> str:
    """The path as text that any console and log can print (undecodable bytes as \\xNN)."""
    return os.fsencode(path).decode("utf-8", "backslashreplace")


def _through_ascii_link(path, make: Callable[[str], object]):
    suffix = "".join(ch for ch in os.path.splitext(os.fsdecode(path))[1] if ch.isascii() and ch.isalnum())
    with tempfile.TemporaryDirectory(prefix="facecap-cv-") as folder:
        link = os.path.join(folder, "media" + (f".{suffix}" if suffix else ""))
        os.symlink(os.path.abspath(os.fsencode(path)), os.fsencode(link))
        return make(link)


def video_capture(path, *args) -> cv2.VideoCapture:
    """cv2.VideoCapture(path, *args) for a file at any path; check isOpened() as usual."""
    if is_utf8(path):
        return cv2.VideoCapture(os.fsdecode(path), *args)
    if not os.path.isfile(os.fsencode(path)):
        raise PathNotOpenable(f"{printable(path)}: no such video file (and the name is not valid UTF-8)")
    return _through_ascii_link(path, lambda name: cv2.VideoCapture(name, *args))


def video_writer(path, *args) -> cv2.VideoWriter:
    """cv2.VideoWriter(path, *args) at any path; check isOpened() as usual."""
    if is_utf8(path):
        return cv2.VideoWriter(os.fsdecode(path), *args)
    return _through_ascii_link(path, lambda name: cv2.VideoWriter(name, *args))


def read_image(path, flags: int = cv2.IMREAD_UNCHANGED) -> np.ndarray | None:
    """cv2.imread(path, flags) at any path: None where OpenCV cannot decode the bytes; OSError if unreadable."""
    with open(path, "rb") as fh:
        data = np.frombuffer(fh.read(), dtype=np.uint8)
    if data.size == 0:
        return None
    return cv2.imdecode(data, flags)

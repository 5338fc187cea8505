"""The head-cam's picture: what the lens and the sensor do to the rendered frame.

A rendered frame is too clean: a real centre camera's lens is focused a little off (slight defocus)
and darkens towards the corners (vignetting); fast head motion smears the face during the exposure
(motion blur); the sensor adds photon shot noise (grows with brightness) and read noise; and the
recorder compresses to H.264 at its bit rate (trainer.actordir.writer, HEADCAM_BITS_PER_PIXEL).
The network must learn through all of it, as it would on real footage.

Must never draw random numbers except from the rng it is given (determinism for a seed), and must
never change the frame's size or type.
"""

from __future__ import annotations

import cv2
import numpy as np

DEFOCUS_SIGMA_PX_AT_1200 = 0.8  # Gaussian blur of the slight focus miss, at a 1200 px wide frame
VIGNETTE_CORNER_GAIN = 0.72  # light reaching the frame's corners, relative to the centre
SHOT_NOISE_GAIN = 0.06  # variance (8-bit units^2) per unit of signal: photon shot noise
READ_NOISE_DN = 1.2  # standard deviation (8-bit units) of the read-out noise
EXPOSURE_S = 1.0 / 60.0  # a head-cam's 180-degree shutter at 30 fps
MIN_BLUR_PX = 0.35  # shorter smears are below what the defocus already does
# The recorder: bits per pixel per frame of a head-mounted H.264 recorder (~20 Mbit/s at 1200x1600x30).
HEADCAM_BITS_PER_PIXEL = 0.35


def headcam_bit_rate(size_wh, fps: float) -> int:
    """H.264 bit rate (bits/s) of a head-cam recorder at this frame size and rate."""
    return int(HEADCAM_BITS_PER_PIXEL * size_wh[0] * size_wh[1] * fps)


class HeadCam:
    """Per-frame optics and sensor of the centre camera at one frame size."""

    def __init__(self, width: int, height: int):
        self.width, self.height = int(width), int(height)
        self.defocus_sigma_px = DEFOCUS_SIGMA_PX_AT_1200 * self.width / 1200.0
        y, x = np.mgrid[0:height, 0:width].astype(np.float32)
        r2 = ((x - 0.5 * width) ** 2 + (y - 0.5 * height) ** 2) / (0.25 * (width**2 + height**2))
        self.vignette = (1.0 - (1.0 - VIGNETTE_CORNER_GAIN) * r2)[..., None].astype(np.float32)

    def blur_kernel(self, motion_px) -> np.ndarray | None:
        """A line kernel along the image motion during the exposure (dx, dy px), or None when too short."""
        dx, dy = float(motion_px[0]), float(motion_px[1])
        length = float(np.hypot(dx, dy))
        if length < MIN_BLUR_PX:
            return None
        size = 2 * int(np.ceil(0.5 * length)) + 3
        kernel = np.zeros((size, size), np.float32)
        c = size // 2
        for s in np.linspace(-0.5, 0.5, max(int(np.ceil(4 * length)), 2)):
            px, py = c + s * dx, c + s * dy
            x0, y0 = int(np.floor(px)), int(np.floor(py))
            fx, fy = px - x0, py - y0
            kernel[y0, x0] += (1 - fx) * (1 - fy)
            kernel[y0, x0 + 1] += fx * (1 - fy)
            kernel[y0 + 1, x0] += (1 - fx) * fy
            kernel[y0 + 1, x0 + 1] += fx * fy
        return kernel / kernel.sum()

    def process(self, frame_bgr: np.ndarray, motion_px, rng: np.random.Generator) -> np.ndarray:
        """Rendered (H, W, 3) uint8 BGR -> what the head-cam records; motion_px is the image motion of
        the face (dx, dy px) during the exposure."""
        image = frame_bgr.astype(np.float32)
        kernel = self.blur_kernel(motion_px)
        if kernel is not None:
            image = cv2.filter2D(image, -1, kernel, borderType=cv2.BORDER_REPLICATE)
        image = cv2.GaussianBlur(image, (0, 0), self.defocus_sigma_px, borderType=cv2.BORDER_REPLICATE)
        image *= self.vignette
        sigma = np.sqrt(SHOT_NOISE_GAIN * np.maximum(image, 0.0) + READ_NOISE_DN**2)
        image += sigma * rng.standard_normal(image.shape, dtype=np.float32)
        return np.clip(image + 0.5, 0, 255).astype(np.uint8)

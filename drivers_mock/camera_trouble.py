"""Camera trouble applied to a rendered frame: exposure changes, motion blur and dropped frames.

It works on the renderer's output, after it, so the renderer is the same with or without it, and it costs nothing
when off (the mock camera does not build one). The effects (``drivers_mock.trouble``: ``camera.exposure``,
``camera.blur``, ``camera.drops``):

* exposure: the auto exposure lags behind the light, so the image's gain wanders (log-gain Gauss-Markov, about
  +-25 % over a few seconds) and now and then jumps (passing from sun to shade) and settles back within ~1.5 s;
* blur: the image smears along the motion during the exposure: sideways by the yaw rate times the exposure time
  times the focal length (a horizontal box filter), at most ``MAX_BLUR_PX``; only colour, as the depth and the
  labels of the frame are what the frame shows;
* drops: a frame now and then is never delivered (``drop_probability`` per frame, about one in 40).

Its noise is its own stream of the run seed, so the effects are the same on every run of that seed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from drivers_mock.trouble import check_device_effects

MAX_BLUR_PX = 31


@dataclass(frozen=True)
class CameraTroubleOptions:
    effects: frozenset[str] = frozenset()  # of "exposure", "blur", "drops"
    gain_sigma: float = 0.25  # of the log gain
    gain_tau_s: float = 3.0
    jump_per_s: float = 0.05  # sudden light changes
    jump_settle_s: float = 1.5
    exposure_s: float = 0.02
    drop_probability: float = 0.025

    def __post_init__(self) -> None:
        check_device_effects("camera", self.effects, "camera")


class CameraTrouble:
    def __init__(self, options: CameraTroubleOptions, fx: float, rate_hz: float, seed: int = 0):
        self.opt = options
        self.fx = fx
        self.dt = 1.0 / rate_hz
        self.rng = np.random.default_rng(np.random.SeedSequence([int(seed), 0xCA3E]))
        self.log_gain = 0.0
        self.jump = 0.0  # log gain of the last sudden change, decaying as the exposure catches up
        self.gain = 1.0
        self.blur_px = 0

    def drop(self) -> bool:
        """Whether this frame is lost (asked once per frame, before it is rendered: a lost frame costs nothing)."""
        u = self.rng.random()
        return "drops" in self.opt.effects and u < self.opt.drop_probability

    def apply(self, bgr: np.ndarray, omega_radps: float) -> np.ndarray:
        """The delivered colour image of a rendered one (``bgr`` itself is not changed)."""
        o = self.opt
        z = self.rng.standard_normal(2)
        out = bgr
        if "exposure" in o.effects:
            a = math.exp(-self.dt / o.gain_tau_s)
            self.log_gain = a * self.log_gain + math.sqrt(1 - a * a) * o.gain_sigma * z[0]
            self.jump *= math.exp(-self.dt / o.jump_settle_s)
            if self.rng.random() < o.jump_per_s * self.dt:
                self.jump = math.copysign(0.5 + 0.2 * abs(z[1]), z[1])
            self.gain = math.exp(self.log_gain + self.jump)
            out = cv2.convertScaleAbs(out, alpha=self.gain)  # saturating, as a sensor clips
        if "blur" in o.effects:
            self.blur_px = min(MAX_BLUR_PX, int(round(abs(omega_radps) * o.exposure_s * self.fx)))
            if self.blur_px >= 2:
                out = cv2.blur(out, (self.blur_px, 1))
        return out

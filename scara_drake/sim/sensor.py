"""Joint position sensor with seeded Gaussian noise."""

import math

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from scara_drake.base.errors import ConfigError
from scara_drake.base.release import weak_callbacks
from scara_drake.sim.faults import corrupt_measurement

_BLOCK = 4096


@weak_callbacks  # no cycle through C++ that the collector cannot free (release.py)
class PositionSensor(LeafSystem):
    """Measures y = (theta1, theta2, theta3, theta4) + n(k) from the plant state.

    Input ``plant_state`` (8, Drake's [q; v] order); output ``y`` (4). The noise is
    white Gaussian with standard deviation ``noise_std`` (scalar or one per joint), held
    over each sampling interval k = floor(t / Ts), then corrupted by the injected sensor
    faults (``faults``, :mod:`scara_drake.sim.faults`; a ``freeze`` repeats the first reading inside
    its interval, the one stateful fault). Otherwise sample k is a pure function of
    ``(seed, k)`` (drawn in blocks of 4096 from a generator seeded with (seed, block)), so
    results do not depend on how often or in which order the port is evaluated.

    ``bias`` (4) is added to every reading and ``resolution`` (4, 0: none) quantizes it, as
    an encoder's count does: y = res round((q + bias + n) / res).
    """

    def __init__(self, noise_std=0.0, seed: int = 0, Ts: float = 1e-3, faults=(), bias=None, resolution=None):
        super().__init__()
        self.set_name("sensor")
        std = np.broadcast_to(np.asarray(noise_std, dtype=float), (4,)).copy()
        if not np.all(np.isfinite(std)) or np.any(std < 0):
            raise ConfigError(f"noise_std = {noise_std!r}: must be finite and >= 0")
        if not Ts > 0:
            raise ConfigError(f"Ts = {Ts!r}: the sampling period must be > 0")
        self.noise_std = std
        self.seed = int(seed)
        self.Ts = float(Ts)
        self.faults = [f for f in faults if f.kind != "torque-limit"]
        self.bias = np.zeros(4) if bias is None else np.broadcast_to(np.asarray(bias, float), (4,)).copy()
        self.resolution = np.zeros(4) if resolution is None else np.broadcast_to(
            np.asarray(resolution, float), (4,)).copy()
        if not (np.all(np.isfinite(self.bias)) and np.all(np.isfinite(self.resolution))
                and np.all(self.resolution >= 0)):
            raise ConfigError(f"bias = {bias!r}, resolution = {resolution!r}: finite, and the resolution >= 0")
        self._offset = bool(self.bias.any())
        self._quantized = bool(self.resolution.any())
        self._step = np.where(self.resolution > 0, self.resolution, 1.0)
        self._noisy = bool(self.noise_std.any())
        self._blocks = {}
        self._held = {}  # what a freeze fault repeats (its first reading), by fault index
        self._state = self.DeclareVectorInputPort("plant_state", 8)
        self.DeclareVectorOutputPort("y", BasicVector(4), self._calc_y,
                                     prerequisites_of_calc={self.time_ticket(),
                                                            self._state.ticket()})

    def noise(self, k: int) -> np.ndarray:
        """The noise sample n(k) added on sampling interval k."""
        if not self._noisy:
            return np.zeros(4)
        block, offset = divmod(int(k), _BLOCK)
        table = self._blocks.get(block)
        if table is None:
            rng = np.random.default_rng([self.seed, block])
            table = rng.standard_normal((_BLOCK, 4)) * self.noise_std
            self._blocks = {block: table}  # keep one block: memory stays bounded
        return table[offset]

    def noise_samples(self, n: int) -> np.ndarray:
        """(n, 4): n(0) .. n(n - 1), the same values as :meth:`noise` (for replaying a run)."""
        if not self.noise_std.any():
            return np.zeros((n, 4))
        blocks = [np.random.default_rng([self.seed, b]).standard_normal((_BLOCK, 4)) * self.noise_std
                  for b in range((n + _BLOCK - 1) // _BLOCK)]
        return np.concatenate(blocks)[:n]

    def sample_index(self, t: float) -> int:
        return math.floor(t / self.Ts + 1e-6)

    def _calc_y(self, context, output):  # once per sample, in the filter's update: kept lean
        q = self._state.Eval(context)[:4]
        k = math.floor(context.get_time() / self.Ts + 1e-6)
        y = q + self.noise(k) if self._noisy else q
        if self._offset:
            y = y + self.bias
        if self._quantized:
            y = np.where(self.resolution > 0, np.round(y / self._step) * self._step, y)
        if self.faults:
            y = corrupt_measurement(y, k * self.Ts, self.faults, self._held)  # faults act per sample, too
        output.SetFromVector(y)

"""ESIM-style event simulation: per-pixel log-intensity references, thresholds, noise.

Each pixel keeps a reference log intensity ``ref``; whenever the (optionally low-passed) log
intensity ``L`` rises to ``ref + C+`` or falls to ``ref - C-`` it emits an ON or OFF event
and moves ``ref`` by one threshold (REFERENCE.md, ESIM). Frames are rendered adaptively: a
base rate, then every interval is split until no pixel's log intensity changes by more than
``max_dlog`` thresholds between samples, or the image moves by at most ``max_flow_px``
pixels (past that, more samples cannot resolve a moving discontinuity). ``L`` is linear between
samples, so every crossing gets an interpolated timestamp.

Sensor effects (:class:`SensorConfig`): per-pixel threshold mismatch (Gaussian, ``C_sigma``),
refractory period (events within it are dropped, the reference still moves, as in ESIM), leak
(the reference drifts down by ``leak_rate_hz * C+`` per second: ON events at about that rate on
a static scene), shot noise (Poisson background events of random polarity, ``shot_rate_hz``
per pixel), hot pixels, and a photoreceptor low-pass whose cutoff falls with intensity
(``lowpass_hz`` at intensity 1: low light means less bandwidth). ``exposure`` scales the
scene's radiance (low light < 1); ``log_eps`` is the dark floor of ``log(eps + I)``.
Noise events do not move references. Results are deterministic for a seed.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import torch

from ..events import Events
from .motion import Trajectory
from .render import Renderer

PRESETS = ("clean", "default", "lowlight", "hdr", "noisy")


@dataclass(frozen=True)
class SensorConfig:
    """Event sensor model; see the module docstring. Times in seconds unless named ``_us``."""

    C_pos: float = 0.2
    C_neg: float = 0.2
    C_sigma: float = 0.03
    refractory_us: float = 100.0
    shot_rate_hz: float = 0.05
    leak_rate_hz: float = 0.05
    hot_fraction: float = 1e-4
    hot_rate_hz: float = 30.0
    lowpass_hz: float | None = None
    exposure: float = 1.0
    log_eps: float = 1e-3
    max_dlog: float = 0.5
    max_flow_px: float = 0.5
    base_rate_hz: float = 500.0
    max_rate_hz: float = 20000.0

    @classmethod
    def preset(cls, name: str, **overrides) -> "SensorConfig":
        """Named settings: ``clean`` (ideal), ``default``, ``lowlight``, ``hdr``, ``noisy``."""
        if name not in PRESETS:
            raise ValueError(f"unknown sensor preset {name!r} (expected one of {PRESETS})")
        base = {
            "clean": dict(C_sigma=0.0, refractory_us=0.0, shot_rate_hz=0.0, leak_rate_hz=0.0, hot_fraction=0.0),
            "default": {},
            "lowlight": dict(exposure=0.03, lowpass_hz=200.0, shot_rate_hz=2.0, leak_rate_hz=0.02, C_sigma=0.05,
                             log_eps=1e-3),
            "hdr": dict(log_eps=1e-5),
            "noisy": dict(C_sigma=0.06, shot_rate_hz=0.5, leak_rate_hz=0.2, hot_fraction=5e-4,
                          refractory_us=500.0),
        }[name]
        return cls(**(base | overrides))


def random_config(rng: np.random.Generator) -> SensorConfig:
    """Domain randomization for training data: thresholds, mismatch, noise, sometimes low light."""
    c = float(rng.uniform(0.12, 0.45))
    cfg = SensorConfig(
        C_pos=c * float(rng.uniform(0.8, 1.25)),
        C_neg=c * float(rng.uniform(0.8, 1.25)),
        C_sigma=c * float(rng.uniform(0.0, 0.25)),
        refractory_us=float(rng.choice([0.0, 50.0, 200.0, 1000.0])),
        shot_rate_hz=float(np.exp(rng.uniform(np.log(0.005), np.log(1.0)))),
        leak_rate_hz=float(np.exp(rng.uniform(np.log(0.005), np.log(0.5)))),
        hot_fraction=float(rng.choice([0.0, 1e-4, 5e-4])),
        max_flow_px=1.0,  # 1 sensor pixel is under half a model-grid cell
        base_rate_hz=250.0,
    )
    if rng.random() < 0.15:
        cfg = replace(cfg, exposure=float(rng.uniform(0.02, 0.2)), lowpass_hz=float(rng.uniform(100, 500)),
                      shot_rate_hz=float(rng.uniform(0.5, 3.0)))
    return cfg


class EventSimulator:
    """Simulates one sensor moving along a trajectory; call :meth:`run` on consecutive spans."""

    def __init__(self, renderer: Renderer, trajectory: Trajectory, config: SensorConfig = SensorConfig(),
                 seed: int = 0, batch: int = 32):
        self.renderer, self.trajectory, self.config = renderer, trajectory, config
        self.batch = int(batch)
        H, W = renderer.shape
        self.width, self.height = W, H
        n = H * W
        dev = renderer.device
        rng = np.random.default_rng(seed)
        self._rng = rng
        c = config

        def thresholds(nominal: float) -> torch.Tensor:
            values = nominal + c.C_sigma * rng.standard_normal(n)
            return torch.as_tensor(np.clip(values, 0.25 * nominal, None), dtype=torch.float32, device=dev)

        self.C_pos, self.C_neg = thresholds(c.C_pos), thresholds(c.C_neg)
        leak = c.leak_rate_hz * np.clip(1 + 0.2 * rng.standard_normal(n), 0, None)
        self._leak = torch.as_tensor(leak, dtype=torch.float32, device=dev) * self.C_pos  # log units per second
        n_hot = int(round(c.hot_fraction * n))
        self.hot_pixels = np.sort(rng.choice(n, n_hot, replace=False)) if n_hot else np.zeros(0, dtype=np.int64)
        self.ref: torch.Tensor | None = None
        self._last_us = torch.full((n,), -1e18, dtype=torch.float64, device=dev)
        self._t: float | None = None
        self._L: torch.Tensor | None = None
        self.samples = 0

    # --- intensity ---------------------------------------------------------------------------

    def _log(self, intensity: torch.Tensor) -> torch.Tensor:
        return torch.log(self.config.log_eps + self.config.exposure * intensity)

    def _render_log(self, times: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
        """Log intensity ``(N, H*W)`` and depth ``(N, H, W)`` at ``times``, rendered in batches."""
        logs, depths = [], []
        for i in range(0, len(times), self.batch):
            frames = self.renderer.render(self.trajectory.poses(times[i : i + self.batch]))
            logs.append(self._log(frames.intensity).reshape(len(frames.depth), -1))
            depths.append(frames.depth)
        self.samples += len(times)
        return torch.cat(logs), torch.cat(depths)

    def start(self, t: float, random_state: bool = False) -> None:
        """Initialize references at time ``t``: equal to the log intensity, or (``random_state``) at a
        random point inside each pixel's threshold band, as in a sensor that has been moving."""
        L, _ = self._render_log(np.array([t]))
        L = L[0]
        self.ref = L.clone()
        if random_state:
            u = torch.as_tensor(self._rng.random(L.numel()), dtype=torch.float32, device=L.device)
            self.ref = L - self.C_pos + u * (self.C_pos + self.C_neg)
        self._t, self._L, self._Lf = t, L, L.clone()
        self._last_us.fill_(-1e18)

    # --- sampling ----------------------------------------------------------------------------

    def _sample_times(self, t0: float, t1: float) -> tuple[np.ndarray, torch.Tensor]:
        """Adaptive sample times in ``(t0, t1]`` and their log intensities (time order)."""
        c = self.config
        n_base = max(1, int(np.ceil((t1 - t0) * c.base_rate_hz)))
        base = np.linspace(t0, t1, n_base + 1)
        L_base, depth = self._render_log(base[1:])
        L_all = torch.cat([self._L[None], L_base])
        dlog = (L_all[1:] - L_all[:-1]).abs().amax(dim=1).cpu().numpy()
        flow = self._flow_bound(base, depth)
        c_min = min(c.C_pos, c.C_neg)
        k_log = np.ceil(dlog / (c.max_dlog * c_min))
        k_flow = np.ceil(flow / c.max_flow_px)
        k_max = max(1, int(np.ceil((t1 - t0) / n_base * c.max_rate_hz)))
        k = np.clip(np.minimum(k_log, k_flow), 1, k_max).astype(int)
        extra = np.concatenate([base[i] + (base[i + 1] - base[i]) * np.arange(1, k[i]) / k[i] for i in range(n_base)])
        if len(extra) == 0:
            return base[1:], L_base
        L_extra, _ = self._render_log(extra)
        times = np.concatenate([base[1:], extra])
        order = np.argsort(times, kind="stable")
        return times[order], torch.cat([L_base, L_extra])[torch.as_tensor(order, device=L_base.device)]

    def _flow_bound(self, times: np.ndarray, depth: torch.Tensor) -> np.ndarray:
        """Upper bound of image motion in pixels over each interval, from poses and nearest depth."""
        T = self.trajectory.poses(times)
        rel = np.einsum("bji,bjk->bik", T[:-1, :3, :3], T[1:, :3, :3])
        angle = np.arccos(np.clip((np.trace(rel, axis1=1, axis2=2) - 1) / 2, -1, 1))
        shift = np.linalg.norm(T[1:, :3, 3] - T[:-1, :3, 3], axis=1)
        d = torch.where(depth > 0, depth, torch.full_like(depth, float("inf"))).flatten(1).amin(dim=1)
        z = np.maximum(d.cpu().numpy(), 0.05)
        z = np.minimum(z, np.concatenate([[z[0]], z[:-1]]))
        focal = self.renderer.focal
        return focal * (1.3 * angle + shift / z)  # 1.3: off-axis pixels move faster than the centre

    # --- events ------------------------------------------------------------------------------

    def run(self, t0: float, t1: float) -> Events:
        """Events in ``(t0, t1]``; the simulator must have been started at or advanced to ``t0``."""
        if self.ref is None:
            self.start(t0)
        if abs(self._t - t0) > 1e-9:
            raise ValueError(f"simulator is at t={self._t}, asked to continue from {t0}")
        times, L = self._sample_times(t0, t1)
        signal = []
        for i, tb in enumerate(times):
            part = self._crossings(self._t, float(tb), L[i])
            self._t = float(tb)
            if part[0].size:
                signal.append(part)
        self._t = t1
        noise = self._noise(t0, t1)
        idx = np.concatenate([p[0] for p in signal] + [noise[0]])
        t_us = np.concatenate([p[1] for p in signal] + [noise[1]])
        pol = np.concatenate([p[2] for p in signal] + [noise[2]])
        order = np.argsort(t_us, kind="stable")
        idx, t_us, pol = idx[order], t_us[order], pol[order]
        return Events((idx % self.width).astype(np.uint16), (idx // self.width).astype(np.uint16),
                      t_us, pol.astype(np.int8), self.width, self.height)

    def _crossings(self, ta: float, tb: float, L1: torch.Tensor) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Events of the linear change from the current state to ``L1`` at ``tb``; updates the state."""
        c = self.config
        dt = tb - ta
        self._L = L1
        if c.lowpass_hz:
            # photoreceptor: first-order low-pass of log intensity, cutoff proportional to intensity
            intensity = (torch.exp(self._Lf) - c.log_eps).clamp(min=1e-6)
            cutoff = c.lowpass_hz * intensity.clamp(max=1.0)
            alpha = 1 - torch.exp(-2 * np.pi * cutoff * dt)
            L1 = self._Lf + alpha * (L1 - self._Lf)
        d0 = self._Lf - self.ref
        self.ref -= self._leak * dt  # leak: the reference drifts down, linearly within the step
        d1 = L1 - self.ref
        n_pos = torch.floor(d1 / self.C_pos).clamp(min=0)
        n_neg = torch.floor(-d1 / self.C_neg).clamp(min=0)
        count = n_pos + n_neg
        pix = torch.nonzero(count > 0)[:, 0]
        self._Lf = L1
        if pix.numel() == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int8)
        on = n_pos[pix] > 0
        n = count[pix]
        C = torch.where(on, self.C_pos[pix], self.C_neg[pix])
        sign = torch.where(on, 1.0, -1.0)
        self.ref[pix] += sign * n * C
        a, b = d0[pix].double(), d1[pix].double()
        slope = (b - a) / dt  # log units per second, |slope| > 0 where events happen
        C = C.double()
        first = ta + (sign.double() * C - a) / slope  # seconds of the first crossing
        step = C / slope.abs()  # seconds between crossings
        first_us, step_us = first * 1e6, step * 1e6
        n = n.long()
        if c.refractory_us > 0:
            last = self._last_us[pix]
            m = torch.ceil(c.refractory_us / step_us).clamp(min=1)  # crossings per refractory period
            k0 = torch.ceil((last + c.refractory_us - first_us) / step_us).clamp(min=0)
            kept = torch.ceil((n - k0) / m).clamp(min=0).long()
        else:
            m = torch.ones_like(first_us)
            k0 = torch.zeros_like(first_us)
            kept = n
        total = int(kept.sum())
        if total == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int8)
        owner = torch.repeat_interleave(torch.arange(len(pix), device=pix.device), kept)
        start = torch.cumsum(kept, 0) - kept
        j = torch.arange(total, device=pix.device) - start[owner]
        k = k0[owner] + j * m[owner]
        t_us = first_us[owner] + k * step_us[owner]
        t_us = torch.minimum(t_us, torch.full_like(t_us, tb * 1e6))
        has = kept > 0
        last_k = k0 + (kept - 1).clamp(min=0) * m
        self._last_us[pix[has]] = (first_us + last_k * step_us)[has]
        return (pix[owner].cpu().numpy(), np.floor(t_us.cpu().numpy()).astype(np.int64),
                sign[owner].cpu().numpy().astype(np.int8))

    def _noise(self, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Shot noise on all pixels and hot-pixel events in ``(t0, t1]``, not affecting references."""
        c, rng = self.config, self._rng
        n_px = self.width * self.height
        dur = t1 - t0
        n_shot = rng.poisson(c.shot_rate_hz * n_px * dur) if c.shot_rate_hz > 0 else 0
        idx = [rng.integers(0, n_px, n_shot)]
        if len(self.hot_pixels):
            counts = rng.poisson(c.hot_rate_hz * dur, len(self.hot_pixels))
            idx.append(np.repeat(self.hot_pixels, counts))
        idx = np.concatenate(idx).astype(np.int64)
        t_us = np.floor((t0 + dur * (1 - rng.random(len(idx)))) * 1e6).astype(np.int64)
        pol = np.where(rng.random(len(idx)) < 0.5, 1, -1).astype(np.int8)
        return idx, t_us, pol

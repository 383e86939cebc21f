"""The world's side of one epoch (paper-scenario.md): the truth moves; each UAV gets its fix (cold
start, losses, cohort outages); every UAV hears each other UAV within the link radius, with the
range measured to it and the state it broadcast at the end of the previous epoch (honest: its
refined position and covariance; malicious: an attack). :class:`SimWorld` yields each epoch as
plain arrays (:class:`Epoch`, :class:`Messages`); it knows nothing of the estimator.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

import fg_refine as fr

from .adversary import make_attack
from .scenario import Scenario
from .world import (
    DENSE_DISCOVERY_MAX,
    RunDraws,
    links_within,
    measured_ranges,
    range_sigma,
    reflect,
)

__all__ = ["SimWorld", "Epoch", "Messages", "cov_diag", "motion_rms_mps", "motion_stat_runs",
           "MOTION_STAT_RUNS", "MOTION_STAT_TRACKS"]

#: The most bytes of attack draws made at a chunk's start (beyond: drawn epoch by epoch).
ATTACK_NOISE_BYTES = 64 * 2**20

#: Runs of truth motion behind :func:`motion_rms_mps`, on seeds of their own (drawn from
#: MOTION_STAT_ENTROPY, apart from every experiment's run_seeds): at most MOTION_STAT_RUNS, and
#: only as many as hold MOTION_STAT_TRACKS UAV tracks (the published 10 UAVs: all 200). A UAV's
#: motion is independent of the others', so a bigger swarm needs fewer runs for the same sample;
#: 200 runs of 10,000 UAVs had cost 30 s and 12 GB (docs/benchmarks.md).
MOTION_STAT_RUNS = 200
MOTION_STAT_TRACKS = 2000
MOTION_STAT_ENTROPY = 0x6D6F74696F6E


def cov_diag(scale: np.ndarray, vertical: float) -> np.ndarray:
    """(..., 3, 3) covariances diag(s^2, s^2, (vertical s)^2)."""
    cov = np.zeros((*scale.shape, 3, 3))
    cov[..., 0, 0] = cov[..., 1, 1] = scale**2
    cov[..., 2, 2] = (vertical * scale) ** 2
    return cov


@dataclass
class Messages:
    """Every message an honest UAV heard this epoch, sorted by receiver: recv (P,) the receiver
    as run * N + uav, send (P,) the sender's UAV index, range_m (P,) and sigma_m (P,) the
    measured range and its sigma, quality (P,) q_ij, rep_pos (P, 3) and rep_cov (P, 3, 3) the
    reported state, no_cov (P,) senders that report no covariance, malicious (P,) the truth
    about the sender; rep_ind (P, 3, 3) the independent part of the reported covariance
    (fg_refine.SwarmNodes.broadcast; a malicious sender claims all of it), or None where the
    estimator broadcasts none."""

    recv: np.ndarray
    send: np.ndarray
    range_m: np.ndarray
    sigma_m: np.ndarray
    quality: np.ndarray
    rep_pos: np.ndarray
    rep_cov: np.ndarray
    no_cov: np.ndarray
    malicious: np.ndarray
    rep_ind: np.ndarray | None = None


def fix_broadcast(fix_pos, fix_cov, available, predicted_pos, predicted_cov):
    """The messages of UAVs that send their raw fix in the epoch it is taken (the joint node's
    and the heard views', fg_refine.joint): the fix and its reported covariance, or where a UAV
    has none its prediction from its own fixes (fg_refine.FixTrack), with the independent part
    (Candidates.independent) the fix's covariance, zero for a prediction (nothing new in it):
    three arrays (R, N, 3), (R, N, 3, 3), (R, N, 3, 3)."""
    fix = available[..., None, None]
    return (np.where(available[..., None], fix_pos, predicted_pos),
            np.where(fix, fix_cov, predicted_cov), np.where(fix, fix_cov, 0.0))


@dataclass
class Epoch:
    """What the world gives epoch t of R runs x N UAVs: truth (R, N, 3); the fixes fix_pos
    (R, N, 3), fix_cov (R, N, 3, 3), available (R, N), low_confidence (cold-start fixes flagged
    by their stack); cold (R, N) the cold-start phase; baseline (R, N, 3) the latest fix held;
    n_heard (R, N); own_fix_attacked (R, N) the fixes an own-fix attack spoofs or jams; the
    messages; measured_vel (R * N, 3) or None; now and the messages' stamp (s); lie_pos (R, N,
    3) and lie_cov (R, N, 3, 3) what every malicious UAV broadcasts this epoch, its claimed
    fix (NaN covariance where it reports none; the rows of honest UAVs are unused);
    reflected (R, N, 3) the coordinates this epoch's move mirrored at a wall."""

    t: int
    now: float
    stamp: float
    truth: np.ndarray
    fix_pos: np.ndarray
    fix_cov: np.ndarray
    available: np.ndarray
    low_confidence: bool
    cold: np.ndarray
    baseline: np.ndarray
    n_heard: np.ndarray
    own_fix_attacked: np.ndarray
    messages: Messages
    measured_vel: np.ndarray | None
    lie_pos: np.ndarray
    lie_cov: np.ndarray
    reflected: np.ndarray


class _Links:
    """Link quality of every heard ordered pair of one epoch, for one run."""

    def __init__(self, scenario: Scenario) -> None:
        self.lk = scenario.links
        self.prr: dict[tuple[int, int], fr.PrrWindow] = {}

    def quality(self, i, j, dist, rng) -> tuple[np.ndarray, np.ndarray]:
        """(q, arrived) per pair. Linear: q = max(0, 1 - d / R), all arrive. RSSI: eq. 3."""
        lk = self.lk
        if lk.model == "linear":
            return np.maximum(0.0, 1.0 - dist / lk.radius_m), np.ones(dist.shape, dtype=bool)
        shadow = rng.normal(0.0, 1.0, dist.shape)
        rssi = (lk.rssi_1m_dbm - 10.0 * lk.path_loss_exponent * np.log10(np.maximum(dist, 0.1))
                + lk.shadowing_db * shadow)
        arrived = rssi >= lk.sensitivity_dbm
        q = np.zeros(dist.shape)
        for k in range(dist.size):
            window = self.prr.setdefault((int(i[k]), int(j[k])), fr.PrrWindow(lk.prr_window))
            window.record(1, int(arrived[k]))
            if arrived[k]:
                q[k] = fr.link_quality(
                    fr.rssi_quality(float(rssi[k]), lk.rssi_floor_dbm, lk.rssi_ceiling_dbm),
                    window.prr, lk.alpha)
        return q, arrived


def _pairs(pos: np.ndarray, radius_m: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(run, i, j) of every ordered in-range pair of every run, sorted by (run, i, j)."""
    r_count, n, _ = pos.shape
    if n <= DENSE_DISCOVERY_MAX:
        diff = pos[:, :, None, :] - pos[:, None, :, :]
        near = np.einsum("rijk,rijk->rij", diff, diff) <= radius_m * radius_m
        near[:, np.arange(n), np.arange(n)] = False
        return np.nonzero(near)
    parts = [links_within(pos[r], radius_m) for r in range(r_count)]
    run_of = np.concatenate([np.full(p[0].shape, r) for r, p in enumerate(parts)])
    return run_of, np.concatenate([p[0] for p in parts]), np.concatenate([p[1] for p in parts])


class SimWorld:
    """R runs of one scenario (one seed each), epoch by epoch; ``world`` a recorded world
    (sim.realdata) instead of the simulated motion and ranging."""

    def __init__(self, scenario: Scenario, seeds, world=None, messages: list | None = None,
                 run_offset: int = 0) -> None:
        self.scenario, self.world, self.log, self.run_offset = scenario, world, messages, \
            run_offset
        fx = scenario.fixes
        self.draws = draws = [RunDraws(scenario, s) for s in seeds]
        self.attacks = [make_attack(scenario.adversary) for _ in seeds]
        self.links = [_Links(scenario) for _ in seeds]
        self.r_count, self.n = len(seeds), scenario.world.n_uavs
        self.pos = np.stack([d.truth0 for d in draws])            # (R, N, 3)
        self.vel = np.stack([d.velocity0 for d in draws])
        self.scale = np.stack([d.scale for d in draws])           # (R, N)
        self.malicious = np.stack([d.malicious for d in draws])
        self.cohort = np.stack([d.cohort for d in draws])
        self.initial = np.stack([d.initial for d in draws])
        if world is not None:  # the same initial errors, around the recorded start
            self.pos = np.repeat(world.truth[0][None], self.r_count, axis=0)
            self.initial = self.initial - np.stack([d.truth0 for d in draws]) + self.pos
        self.initial_cov = cov_diag(self.scale, fx.vertical_factor)
        self.accel = np.stack([d.accel for d in draws])           # (R, T, N, 3)
        self.fix_noise = np.stack([d.fix_noise for d in draws])
        self.loss_u = np.stack([d.loss_u for d in draws])
        self.vel_noise = np.stack([d.velocity_noise for d in draws]) \
            if fx.velocity_sigma_mps > 0 else None
        self.baseline = self.initial.copy()
        #: (R, T, N, 3) every run's broadcast draws of the attack, when it draws one block an
        #: epoch and they fit in ATTACK_NOISE_BYTES (else None: drawn epoch by epoch)
        self.attack_noise = self._attack_noise()
        #: (R, N, 3) the coordinates the last step mirrored at a wall (never for a recording)
        self.reflected = np.zeros((self.r_count, self.n, 3), dtype=bool)

    def _move(self, t: int) -> np.ndarray | None:
        """Truth to epoch t; the velocity sensor's reading of this epoch's motion (or None)."""
        sc, fx = self.scenario, self.scenario.fixes
        prev_pos = self.pos.copy() if self.vel_noise is not None and self.world is not None \
            else None
        if self.world is None:
            self.vel += self.accel[:, t]
            np.clip(self.vel, -sc.motion.speed_clip_mps, sc.motion.speed_clip_mps, out=self.vel)
            self.pos += self.vel * sc.world.dt_s
            self.reflected = (self.pos < 0.0) | (self.pos > sc.world.box_m)
            reflect(self.pos, self.vel, sc.world.box_m)
        else:
            self.pos = np.repeat(self.world.truth[t][None], self.r_count, axis=0)
        if self.vel_noise is None:
            return None
        true_vel = self.vel if self.world is None else (self.pos - prev_pos) / sc.world.dt_s
        return (true_vel + fx.velocity_sigma_mps * self.vel_noise[:, t]).reshape(-1, 3)

    def _fixes(self, t: int):
        """(fix_pos, fix_cov, available, cold) of epoch t; the baseline is updated."""
        fx = self.scenario.fixes
        cold_window = t < fx.cold_epochs
        s_eff = self.scale * (fx.cold_factor if cold_window else 1.0)
        fix_pos = self.pos + self.fix_noise[:, t] * np.stack(
            [s_eff, s_eff, fx.vertical_factor * s_eff], -1)
        fix_cov = cov_diag(s_eff, fx.vertical_factor)
        cohort_out = self.cohort & (t < fx.cohort_epochs)
        missing = ((self.loss_u[:, t] < fx.loss_probability) & (t >= fx.cold_epochs)) | cohort_out
        available = ~missing
        for r, d in enumerate(self.draws):  # the own-fix attacks spoof or jam victims' fixes
            if d.own_fix is not None:
                d.own_fix.apply(t, self.scenario.world.dt_s, self.pos[r], fix_pos[r],
                                available[r], d.n_victims)
        self.baseline = np.where(available[..., None], fix_pos, self.baseline)
        return fix_pos, fix_cov, available, cold_window | cohort_out

    def _ranges(self, t: int):
        """(run, i, j, dist, sigma, measured range) of every pair that hears the other."""
        if self.world is None:
            run_of, i, j = _pairs(self.pos, self.scenario.links.radius_m)
        else:  # the recorded pairs of this epoch, the same in every run
            wi, wj, w_range, w_sigma = self.world.ranges(t)
            run_of = np.repeat(np.arange(self.r_count), wi.size)
            i, j = np.tile(wi, self.r_count), np.tile(wj, self.r_count)
        diff = self.pos[run_of, i] - self.pos[run_of, j]
        dist = np.sqrt(np.einsum("pk,pk->p", diff, diff))
        if self.world is None:
            per_run = np.bincount(run_of, minlength=self.r_count)
            sig = range_sigma(dist, self.scenario)
            noise = np.concatenate([d.rng["ranging"].normal(0.0, 1.0, per_run[r])
                                    for r, d in enumerate(self.draws)])
            return run_of, i, j, dist, sig, self._measure(dist, sig, noise, run_of, i, j,
                                                           per_run)
        return run_of, i, j, dist, np.tile(w_sigma, self.r_count), np.tile(w_range, self.r_count)

    def _measure(self, dist, sig, noise, run_of, i, j, per_run) -> np.ndarray:
        """The measured ranges: published d + sigma n clipped at 0, or with the scenario's link
        errors (sim.world.measured_ranges)."""
        rg = self.scenario.ranging
        if not (rg.bias_sigma_m or rg.scale_sigma or rg.nlos_probability):
            return np.maximum(dist + noise * sig, 0.0)
        nlos_u = nlos_excess = None
        if rg.nlos_probability > 0.0:
            nlos_u = np.concatenate([d.rng["nlos"].random(per_run[r])
                                     for r, d in enumerate(self.draws)])
            nlos_excess = np.concatenate([d.rng["nlos"].exponential(rg.nlos_mean_m, per_run[r])
                                          for r, d in enumerate(self.draws)])
        bounds = np.concatenate([[0], np.cumsum(per_run)])  # pairs are sorted by run
        out = np.empty(dist.shape)
        for r, d in enumerate(self.draws):  # each run's links have their own errors
            sl = slice(bounds[r], bounds[r + 1])
            out[sl] = measured_ranges(dist[sl], sig[sl], noise[sl], self.scenario, d.link_key,
                                      i[sl], j[sl], None if nlos_u is None else nlos_u[sl],
                                      None if nlos_excess is None else nlos_excess[sl])
        return out

    def _attack_noise(self) -> np.ndarray | None:
        w = self.scenario.world
        if not self.attacks[0].predraws or \
                self.r_count * w.epochs * self.n * 3 * 8 > ATTACK_NOISE_BYTES:
            return None
        return np.stack([a.noise(d.rng["adversary_noise"], w.epochs, self.n)
                         for a, d in zip(self.attacks, self.draws, strict=True)])

    def _attack(self, t: int, run_of, j, noisy):
        """The attackers' broadcasts (positions, covariances or None, which runs report one)
        and their tampering with the ranges measured to them (in place)."""
        r_count, n = self.r_count, self.n
        to_bad = self.malicious[run_of, j]
        bounds = np.concatenate([[0], np.cumsum(np.bincount(run_of, minlength=r_count))])
        if self.attack_noise is not None:  # every run at once, from the draws made at start
            attack = self.attacks[0]
            spoof_pos, spoof_cov = attack.drawn(self.pos, self.attack_noise[:, t])
            if attack.tampers_ranges:
                hit = np.flatnonzero(to_bad)
                noisy[hit] = attack.ranges(t, noisy[hit], None)
            return spoof_pos, spoof_cov, np.full(r_count, spoof_cov is not None), bounds
        spoof_pos = np.empty((r_count, n, 3))
        spoof_cov = None
        has_cov = np.zeros(r_count, dtype=bool)
        for r, d in enumerate(self.draws):
            attack = self.attacks[r]
            sp, sc = attack.broadcast(t, self.pos[r], self.malicious[r], d.rng["adversary_noise"])
            spoof_pos[r] = sp
            if sc is not None:
                if spoof_cov is None:
                    spoof_cov = np.repeat(np.eye(3)[None, None], r_count, 0).repeat(n, 1)
                spoof_cov[r] = sc
                has_cov[r] = True
            if attack.tampers_ranges:  # ranges measured to its UAVs (pairs sorted by run)
                hit = bounds[r] + np.flatnonzero(to_bad[bounds[r]:bounds[r + 1]])
                if hit.size:
                    noisy[hit] = attack.ranges(t, noisy[hit], d.rng["adversary_noise"])
        return spoof_pos, spoof_cov, has_cov, bounds

    def _quality(self, run_of, i, j, dist, bounds):
        """(q, arrived) of every pair."""
        if self.scenario.links.model == "linear":
            return np.maximum(0.0, 1.0 - dist / self.scenario.links.radius_m), \
                np.ones(dist.shape, dtype=bool)
        q = np.empty(dist.shape)
        arrived = np.empty(dist.shape, dtype=bool)
        for r, d in enumerate(self.draws):
            sl = slice(bounds[r], bounds[r + 1])
            q[sl], arrived[sl] = self.links[r].quality(i[sl], j[sl], dist[sl], d.rng["links"])
        return q, arrived

    def epoch(self, t: int, broadcast_pos: np.ndarray, broadcast_cov: np.ndarray,
              broadcast_ind: np.ndarray | None = None, raw_fixes: bool = False) -> Epoch:
        """Epoch t, given what every UAV broadcast at the end of epoch t - 1 (positions,
        covariances and, or None, their independent parts: (R, N, 3) and (R, N, 3, 3)); with
        ``raw_fixes`` the broadcasts given are each UAV's prediction from its own fixes, and a
        UAV with a fix this epoch sends that instead (fix_broadcast)."""
        measured_vel = self._move(t)
        fix_pos, fix_cov, available, cold = self._fixes(t)
        if raw_fixes:
            broadcast_pos, broadcast_cov, broadcast_ind = fix_broadcast(
                fix_pos, fix_cov, available, broadcast_pos, broadcast_cov)
        run_of, i, j, dist, sig, noisy = self._ranges(t)
        spoof_pos, spoof_cov, has_cov, bounds = self._attack(t, run_of, j, noisy)
        # the yardstick [adversary] unheard: nobody hears the liars (their pairs are drawn as
        # always, so the honest pairs' draws are those of the heard world, and then dropped)
        audible = ~self.malicious[run_of, j] if self.scenario.adversary.unheard else None
        hearer = run_of * self.n + i
        n_heard = np.bincount(hearer if audible is None else hearer[audible],
                              minlength=self.r_count * self.n).reshape(self.r_count, self.n)
        q, arrived = self._quality(run_of, i, j, dist, bounds)
        keep = arrived & ~self.malicious[run_of, i]
        if audible is not None:
            keep &= audible
        run_of, i, j, dist, sig, noisy, q = (x[keep] for x in (run_of, i, j, dist, sig, noisy, q))
        bad = self.malicious[run_of, j]
        rep_pos = np.where(bad[:, None], spoof_pos[run_of, j], broadcast_pos[run_of, j])
        rep_cov = broadcast_cov[run_of, j]
        if spoof_cov is not None:
            rep_cov = np.where(bad[:, None, None], spoof_cov[run_of, j], rep_cov)
        rep_ind = None
        if broadcast_ind is not None:
            rep_ind = np.where(bad[:, None, None], rep_cov, broadcast_ind[run_of, j])
        msgs = Messages(run_of * self.n + i, j, noisy, sig, q, rep_pos, rep_cov,
                        bad & ~has_cov[run_of], bad, rep_ind)
        if self.log is not None:
            self._log(t, msgs, dist)
        dt = self.scenario.world.dt_s
        fx = self.scenario.fixes
        lie_cov = np.full((self.r_count, self.n, 3, 3), np.nan)
        if spoof_cov is not None:
            lie_cov[has_cov] = spoof_cov[has_cov]
        return Epoch(t, t * dt, (t - 1) * dt, self.pos, fix_pos, fix_cov, available,
                     bool(t < fx.cold_epochs and fx.cold_low_confidence), cold,
                     self.baseline, n_heard, self._attacked(t), msgs, measured_vel, spoof_pos,
                     lie_cov, self.reflected)

    def _attacked(self, t: int) -> np.ndarray:
        if all(d.own_fix is None for d in self.draws):
            return np.zeros((self.r_count, self.n), dtype=bool)
        return np.stack([d.own_fix.attacked(t) if d.own_fix is not None
                         else np.zeros(self.n, dtype=bool) for d in self.draws])

    def _log(self, t: int, m: Messages, dist: np.ndarray) -> None:
        """One dict per message (``sim.run(messages=...)``)."""
        for k in range(m.recv.size):
            r, i, j = divmod(int(m.recv[k]), self.n) + (int(m.send[k]),)
            self.log.append({
                "run": self.run_offset + r, "epoch": t, "uav": i, "neighbour": j,
                "malicious": bool(m.malicious[k]), "true_range_m": float(dist[k]),
                "range_m": float(m.range_m[k]), "range_sigma_m": float(m.sigma_m[k]),
                "quality": float(m.quality[k]), "reported_x": m.rep_pos[k, 0],
                "reported_y": m.rep_pos[k, 1], "reported_z": m.rep_pos[k, 2],
                "truth_x": self.pos[r, j, 0], "truth_y": self.pos[r, j, 1],
                "truth_z": self.pos[r, j, 2],
            })


def motion_rms_mps(scenario: Scenario, world=None) -> float:
    """The RMS per-axis change (m/s) of a UAV's mean velocity (p^k - p^{k-1}) / dt from one step
    to the next: the second moment of the platform's real motion, its walls and speed limit
    included, which the N(0, accel_sigma_mps^2) of the motion section alone understates.

    Simulated worlds: over :func:`motion_stat_runs` runs of the truth motion alone, on seeds
    no experiment uses (a property of the world model, not of any estimate). A recorded world
    (sim.realdata): over its own truth."""
    if world is not None:
        return _rms_change(np.asarray(world.truth, dtype=float), scenario.world.dt_s)
    return _simulated_motion_rms(scenario.world, scenario.motion)


def motion_stat_runs(n_uavs: int) -> int:
    """Runs behind a simulated world's motion_rms_mps: ceil(MOTION_STAT_TRACKS / n_uavs), at
    most MOTION_STAT_RUNS (the first of the same seeds, so a swarm of 10 or fewer UAVs uses all
    of them)."""
    return min(MOTION_STAT_RUNS, -(-MOTION_STAT_TRACKS // n_uavs))


@functools.lru_cache(maxsize=32)
def _simulated_motion_rms(world, motion) -> float:
    """motion_rms_mps of a simulated world (its world and motion sections decide it)."""
    seeds = np.random.SeedSequence(MOTION_STAT_ENTROPY).generate_state(
        motion_stat_runs(world.n_uavs))
    sw = SimWorld(Scenario(world=world, motion=motion), [int(s) for s in seeds])
    steps = [sw.pos.copy()]
    for t in range(world.epochs):
        sw._move(t)
        steps.append(sw.pos.copy())
    return _rms_change(np.stack(steps), world.dt_s)


def _rms_change(truth: np.ndarray, dt_s: float) -> float:
    """RMS of the second difference of positions (T, ..., 3) over dt (m/s); NaN when fewer than
    three positions."""
    change = np.diff(truth, n=2, axis=0) / dt_s
    return float(np.sqrt(np.mean(change**2))) if change.size else math.nan

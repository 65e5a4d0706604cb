"""The CPG data set of hexapod walking, made at run time from coupled phase oscillators."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["GAITS", "JOINTS", "LEGS", "DataConfig", "cpg_trajectories", "make_dataset"]

#: legs in the order of the state: left front, middle, hind, then right front, middle, hind
LEGS = ("L1", "L2", "L3", "R1", "R2", "R3")
#: joints of each leg (coxa swings the leg forward and back, femur lifts it, tibia bends the knee)
JOINTS = ("coxa", "femur", "tibia")
#: gait name -> (stepping frequency in Hz, phase of each leg in cycles)
GAITS: dict[str, tuple[float, tuple[float, ...]]] = {
    # two tripods in anti-phase: L1, L3, R2 against L2, R1, R3
    "tripod": (1.6, (0.0, 0.5, 0.0, 0.5, 0.0, 0.5)),
    # three pairs of diagonal legs, a third of a cycle apart
    "tetrapod": (1.1, (0.0, 1 / 3, 2 / 3, 2 / 3, 0.0, 1 / 3)),
    # a metachronal wave from the hind legs forward, the right side half a cycle behind the left
    "wave": (0.7, (2 / 6, 1 / 6, 0.0, 5 / 6, 4 / 6, 3 / 6)),
}


@dataclass(frozen=True)
class DataConfig:
    """The CPG data set of hexapod walking.

    :param train_trajectories: trajectories to train on
    :param test_trajectories: held-out trajectories the errors are measured on
    :param length: states per trajectory
    :param dt: seconds between states
    :param coupling: strength of the oscillators' pull towards the gait's phase pattern (1/s)
    :param phase_noise: phase diffusion of each oscillator (rad per sqrt(s))
    :param frequency_jitter: relative spread of each trajectory's stepping frequency
    :param observation_noise: noise on each joint angle (rad)
    :param seed: seed of the data (the same for every run of an experiment)
    """

    train_trajectories: int = 200
    test_trajectories: int = 20
    length: int = 60
    dt: float = 0.05
    coupling: float = 3.0
    phase_noise: float = 0.1
    frequency_jitter: float = 0.02
    observation_noise: float = 0.02
    seed: int = 2020

    def __post_init__(self) -> None:
        for name in ("train_trajectories", "test_trajectories"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)} must be >= 1")
        if self.length < 2:
            raise ValueError(f"length={self.length} must be >= 2")
        for name in ("dt", "coupling", "phase_noise", "frequency_jitter", "observation_noise"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0) or (name == "dt" and value == 0):
                raise ValueError(f"{name}={value} must be finite and {'> 0' if name == 'dt' else '>= 0'}")


def cpg_trajectories(count: int, config: DataConfig, rng: np.random.Generator) -> tuple[np.ndarray, list[str]]:
    """Joint angles of hexapod walking from coupled phase oscillators, one per leg.

    Leg ``i`` has a phase ``phi_i`` (rad) that advances at the gait's frequency and is pulled
    towards the gait's pattern by the other legs (Kuramoto coupling):
    ``dphi_i = (2 pi f + coupling / 6 * sum_j sin(phi_j - phi_i - 2 pi (p_j - p_i))) dt + phase_noise dW``.
    Its joints follow the phase: the coxa swings as ``sin(phi)``, the femur lifts the leg during the
    swing (a bump around ``phi = 0``), the tibia bends as ``cos(phi)``; the right legs mirror the coxa.

    :param count: number of trajectories
    :param config: the data set's settings
    :param rng: random numbers for gaits, frequencies, initial phases and noise
    :return: the joint angles, shape ``(count, length, 18)``, and the gait of each trajectory
    """
    names = list(GAITS)
    gaits = [names[i] for i in rng.integers(len(names), size=count)]
    legs = len(LEGS)
    states = np.empty((count, config.length, legs * len(JOINTS)))
    mirror = np.array([1.0 if leg.startswith("L") else -1.0 for leg in LEGS])
    for index, gait in enumerate(gaits):
        frequency, pattern = GAITS[gait]
        frequency *= 1.0 + config.frequency_jitter * rng.uniform(-1.0, 1.0)
        offsets = 2.0 * np.pi * np.asarray(pattern)
        # the desired phase difference phi_j - phi_i
        desired = offsets[None, :] - offsets[:, None]
        amplitudes = rng.uniform(0.8, 1.2, size=len(JOINTS)) * np.array([0.5, 0.4, 0.3])
        phi = rng.uniform(0.0, 2.0 * np.pi, size=legs)
        for t in range(config.length):
            coxa = mirror * amplitudes[0] * np.sin(phi)
            femur = amplitudes[1] * (np.exp(2.0 * (np.cos(phi) - 1.0)) - 0.3)
            tibia = amplitudes[2] * np.cos(phi) - 0.5
            states[index, t] = np.stack([coxa, femur, tibia], axis=1).ravel()
            pull = np.sin(phi[None, :] - phi[:, None] - desired).sum(axis=1) * config.coupling / legs
            phi = phi + (2.0 * np.pi * frequency + pull) * config.dt
            phi = phi + config.phase_noise * math.sqrt(config.dt) * rng.standard_normal(legs)
    states += config.observation_noise * rng.standard_normal(states.shape)
    return states, gaits


def make_dataset(config: DataConfig) -> tuple[np.ndarray, np.ndarray]:
    """The training and held-out trajectories, standardized with the training set's statistics.

    The two come from independent streams of ``config.seed``, so that changing the number of
    training trajectories leaves the held-out set as it is.

    :param config: the data set's settings
    :return: ``(train, test)``, float32 arrays of shape ``(trajectories, length, 18)``
    """
    train_seed, test_seed = np.random.SeedSequence(config.seed).spawn(2)
    train, _ = cpg_trajectories(config.train_trajectories, config, np.random.default_rng(train_seed))
    test, _ = cpg_trajectories(config.test_trajectories, config, np.random.default_rng(test_seed))
    mean = train.mean(axis=(0, 1))
    std = train.std(axis=(0, 1))
    return ((train - mean) / std).astype(np.float32), ((test - mean) / std).astype(np.float32)

"""An independent float64 implementation of the d-AmsGrad / td-AmsGrad equations, written from the
issue and the paper rather than from the package's code."""

from __future__ import annotations

import math

import numpy as np


class ReferenceDAmsGrad:
    """Plain NumPy d-AmsGrad for one list of arrays, one param group."""

    def __init__(self, params: list[np.ndarray], lr: float, betas: tuple[float, float], beta3: float, eps: float,
                 weight_decay: float, k_dof: float) -> None:  # fmt: skip
        self.params = [np.array(p, dtype=np.float64) for p in params]
        self.lr, (self.beta1, self.beta2), self.beta3 = lr, betas, beta3
        self.eps, self.weight_decay, self.k_dof = eps, weight_decay, k_dof
        self.m = [np.zeros_like(p) for p in self.params]
        self.v = [np.zeros_like(p) for p in self.params]
        self.v_max = [np.zeros_like(p) for p in self.params]
        self.W = [self.beta1 / (1 - self.beta1) for _ in self.params]
        self.t = 0
        self.replaced = 0
        self.total = 0

    def step(self, grads: list[np.ndarray]) -> None:
        self.t += 1
        t = self.t
        for i, (theta, g) in enumerate(zip(self.params, grads)):
            g = np.asarray(g, dtype=np.float64) + self.weight_decay * theta
            if math.isinf(self.k_dof):
                self.m[i] = self.beta1 * self.m[i] + (1 - self.beta1) * g
            else:
                d = g.size
                nu = self.k_dof * d
                w = (nu + d) / (nu + np.sum((g - self.m[i]) ** 2 / (self.v[i] + self.eps)))
                beta_w = self.W[i] / (self.W[i] + w)
                self.W[i] = self.beta1 * (self.W[i] + w)
                self.m[i] = beta_w * self.m[i] + (1 - beta_w) * g
            self.v[i] = self.beta2 * self.v[i] + (1 - self.beta2) * g**2
            replaced = self.v[i] >= self.beta3 * self.v_max[i]
            self.replaced += int(replaced.sum())
            self.total += g.size
            self.v_max[i] = np.maximum(self.beta3 * self.v_max[i], self.v[i])
            theta -= self.lr / (1 - self.beta1**t) * self.m[i] / (np.sqrt(self.v_max[i] / (1 - self.beta2**t)) + self.eps)

    def replacement_rate(self) -> float:
        rate = self.replaced / self.total
        self.replaced = self.total = 0
        return rate

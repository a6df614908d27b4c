"""The forward model F_k: psi(s_t), target box (lower, upper) -> predicted psi(s_{t+k}).

One shared (32, 32) ReLU MLP conditioned on the target box (reference code), trained with MSE and
Adam on the Commander's transitions of the visited pairs that have enough data (paper Table 2).
Inputs and outputs are normalised by the psi box inside training; `to_network()` folds that
normalisation into the first and last layers, so the saved `reach.Network` is exactly the
function F_k on raw psi coordinates: (3d) -> (d), as `verify` expects.

The stability test (paper App. B, "every time the transition (G_i, G_j) is explored, the error
is evaluated and stored"): once a pair is modelled, each of its transitions is predicted by F_k
as it stood when the transition was explored (before the episode's training round) and that
error is kept; the pair is stable when the last `window` errors are all below sigma. A policy
that still changes makes fresh transitions hard to predict, which is what the test is for.
`stability="code"`: the model's MSE on the pair's data after each round is kept, and the pair is
stable when its last decrease is under 1e-3.
"""
from __future__ import annotations

from collections import deque

import numpy as np
import torch
from torch import nn

import reach
from .config import ForwardModelConfig
from .td3 import make_adam, mlp

__all__ = ["ForwardModel", "TransitionStore"]


class TransitionStore:
    """The Commander's k-step transitions, preallocated: psi (d), target bounds (2d), psi after k
    steps (d), the target box's uid and the index of the box holding psi (kept current on splits)."""

    def __init__(self, capacity: int, d: int):
        self.capacity, self.d = capacity, d
        self.psi = np.zeros((capacity, d))
        self.target = np.zeros((capacity, 2 * d))
        self.psi_next = np.zeros((capacity, d))
        self.target_uid = np.full(capacity, -1, np.int64)
        self.start = np.full(capacity, -1, np.int64)
        self.ptr = self.size = 0

    def add(self, psi, t_lo, t_hi, psi_next, target_uid: int, start: int) -> None:
        i = self.ptr
        self.psi[i], self.psi_next[i] = psi, psi_next
        self.target[i, : self.d], self.target[i, self.d:] = t_lo, t_hi
        self.target_uid[i], self.start[i] = target_uid, start
        self.ptr, self.size = (i + 1) % self.capacity, min(self.size + 1, self.capacity)

    def on_split(self, partition, i: int) -> None:
        rows = np.flatnonzero(self.start[: self.size] == i)
        if len(rows):
            self.start[rows] = partition.lookup(self.psi[rows])

    def rows(self, start: int, target_uid: int) -> np.ndarray:
        n = self.size
        return np.flatnonzero((self.start[:n] == start) & (self.target_uid[:n] == target_uid))

    def recent(self, rows: np.ndarray, n: int) -> np.ndarray:
        """The `n` most recently written of `rows`."""
        if len(rows) <= n:
            return rows
        age = (self.ptr - 1 - rows) % self.capacity
        return rows[np.argsort(age)[:n]]

    def state_dict(self) -> dict:
        return {k: getattr(self, k).copy() for k in ("psi", "target", "psi_next", "target_uid", "start")} | {
            "ptr": self.ptr, "size": self.size}

    def load_state_dict(self, s: dict) -> None:
        for k in ("psi", "target", "psi_next", "target_uid", "start"):
            setattr(self, k, np.array(s[k]))
        self.ptr, self.size = s["ptr"], s["size"]


class ForwardModel:
    def __init__(self, low, high, cfg: ForwardModelConfig, seed: int = 0):
        self.cfg = cfg
        self.d = len(low)
        low, high = np.asarray(low, float), np.asarray(high, float)
        self.mean = torch.tensor((low + high) / 2, dtype=torch.float32)
        self.scale = torch.tensor((high - low) / 2, dtype=torch.float32)
        self.in_mean = torch.cat([self.mean] * 3)
        self.in_scale = torch.cat([self.scale] * 3)
        torch.manual_seed(seed)
        self.net = mlp(3 * self.d, cfg.hidden, self.d)  # on normalised inputs and outputs
        self.opt = make_adam(self.net.parameters(), cfg.lr)
        self.gen = torch.Generator().manual_seed(seed)
        self.errors: dict[tuple[int, int], deque] = {}
        self.trained = False

    # ----------------------------------------------------------------------------- model
    def predict(self, psi, t_lo, t_hi) -> np.ndarray:
        x = torch.as_tensor(np.concatenate([psi, t_lo, t_hi], -1), dtype=torch.float32)
        with torch.no_grad():
            y = self.net((x - self.in_mean) / self.in_scale) * self.scale + self.mean
        return y.numpy()

    def train(self, x: np.ndarray, y: np.ndarray) -> float:
        """`epochs` passes of minibatch Adam over (x (n, 3d), y (n, d)), more passes if that is
        fewer than `min_updates` Adam steps; returns the last epoch's mean loss."""
        xs = (torch.as_tensor(x, dtype=torch.float32) - self.in_mean) / self.in_scale
        ys = (torch.as_tensor(y, dtype=torch.float32) - self.mean) / self.scale
        n, bs, last = len(xs), self.cfg.batch_size, float("nan")
        # The paper's epochs are over >= 5000 transitions per pair (hundreds of steps); with a
        # small `min_pair_steps` an epoch is a few steps and F_k would barely move.
        epochs = max(self.cfg.epochs, -(-self.cfg.min_updates // -(-n // bs)))
        for _ in range(epochs):
            perm = torch.randperm(n, generator=self.gen)
            tot = 0.0
            for a in range(0, n, bs):
                idx = perm[a:a + bs]
                loss = ((self.net(xs[idx]) - ys[idx]) ** 2).mean()
                self.opt.zero_grad(set_to_none=True)
                loss.backward()
                self.opt.step()
                tot += float(loss.detach()) * len(idx)
            last = tot / n
        self.trained = True
        return last

    def transition_errors(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """(n,) squared error of each prediction on (x, y), averaged over the d coordinates
        (raw psi units^2: the MSE of one transition)."""
        d = self.d
        pred = self.predict(x[:, :d], x[:, d:2 * d], x[:, 2 * d:])
        return ((pred - y) ** 2).mean(-1)

    def error(self, x: np.ndarray, y: np.ndarray) -> float:
        """MSE in raw psi units of the prediction on (x, y)."""
        return float(self.transition_errors(x, y).mean())

    # ----------------------------------------------------------------------------- a round
    def learn_round(self, store: TransitionStore, pairs, new_rows) -> list[bool]:
        """One round after an episode (paper Algorithm 1, App. B) over the modelled pairs
        `pairs` [(i, key, rows)]: i the start box's index, key = (start uid, target uid), rows
        the pair's recent transitions in `store`; `new_rows` the rows written in the episode.
        Records the stability errors (paper: each of the episode's transitions of a pair,
        predicted before training on it; code: the pair's MSE after training), trains F_k on the
        pairs' rows and returns whether each pair is stable."""
        st = store
        if self.cfg.stability == "paper" and self.trained:
            new = np.asarray(new_rows, dtype=np.int64)
            for i, key, _ in pairs:
                r = new[(st.start[new] == i) & (st.target_uid[new] == key[1])]
                for e in self.transition_errors(np.concatenate([st.psi[r], st.target[r]], 1), st.psi_next[r]):
                    self.record_error(key, float(e))
        rows = np.concatenate([r for *_, r in pairs])
        self.train(np.concatenate([st.psi[rows], st.target[rows]], 1), st.psi_next[rows])
        if self.cfg.stability == "code":
            for _, key, r in pairs:
                self.record_error(key, self.error(np.concatenate([st.psi[r], st.target[r]], 1), st.psi_next[r]))
        return [self.is_stable(key) for _, key, _ in pairs]

    # ----------------------------------------------------------------------------- stability
    def record_error(self, key: tuple[int, int], err: float) -> None:
        self.errors.setdefault(key, deque(maxlen=self.cfg.stability_window)).append(err)

    def is_stable(self, key: tuple[int, int]) -> bool:
        e = self.errors.get(key)
        if not e:
            return False
        if self.cfg.stability == "code":
            return len(e) >= 2 and abs(e[-2] - e[-1]) < 1e-3
        return len(e) == self.cfg.stability_window and max(e) < self.cfg.stability_sigma

    # ----------------------------------------------------------------------------- reach
    def _raw_layers(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """(W, b) in float64 of F_k on raw coordinates: the normalisation folded in."""
        lins = [m for m in self.net if isinstance(m, nn.Linear)]
        pairs = [(l.weight.detach().double().clone(), l.bias.detach().double().clone()) for l in lins]
        W0, b0 = pairs[0]
        inv = 1.0 / self.in_scale.double()
        pairs[0] = (W0 * inv, b0 - (W0 * inv) @ self.in_mean.double())
        WL, bL = pairs[-1]
        s, m = self.scale.double(), self.mean.double()
        pairs[-1] = (WL * s[:, None], bL * s + m)
        return pairs

    def to_network(self) -> reach.Network:
        """F_k as a `reach.Network`: input (psi (d), target lower (d), target upper (d))."""
        return reach.Network.from_layers(self._raw_layers(), meta={
            "what": "STAR forward model F_k", "input": "psi(s), G_target lower, G_target upper",
            "output": "psi(s) k steps later", "d": self.d})

    def network_for_target(self, t_lo, t_hi) -> reach.Network:
        """F_k(., G_j) with the target box fixed: input psi (d) only. The target inputs are
        folded into the first bias exactly (the degenerate bounds of G_j of the reference)."""
        pairs = self._raw_layers()
        W0, b0 = pairs[0]
        d = self.d
        t = torch.as_tensor(np.concatenate([t_lo, t_hi]), dtype=torch.float64)
        pairs[0] = (W0[:, :d].clone(), b0 + W0[:, d:] @ t)
        return reach.Network.from_layers(pairs)

    def state_dict(self) -> dict:
        return {"net": self.net.state_dict(), "opt": self.opt.state_dict(), "gen": self.gen.get_state(),
                "errors": {f"{a},{b}": list(v) for (a, b), v in self.errors.items()}, "trained": self.trained}

    def load_state_dict(self, s: dict) -> None:
        self.net.load_state_dict(s["net"])
        self.opt.load_state_dict(s["opt"])
        self.gen.set_state(s["gen"])
        self.trained = s["trained"]
        self.errors = {}
        for k, v in s["errors"].items():
            a, b = map(int, k.split(","))
            self.errors[(a, b)] = deque(v, maxlen=self.cfg.stability_window)

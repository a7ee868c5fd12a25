"""Observation history: what lets a policy act well under delay, written once.

A policy with `obs_history` K (its card's `spec.obs_history`) sees, at each step, one input
vector of the last K observations and the last K - 1 actions it sent, newest first:

    x_t = [o_t, o_{t-1}, ..., o_{t-K+1}, a_{t-1}, ..., a_{t-K+1}]      K N + (K - 1) act_dim values

At an episode's start the history is filled with the first observation and with the centre
of the action bounds ((low + high) / 2: zeros for every MuJoCo env) for the actions not yet
sent. K = 1 is the observation alone, exactly as without a history.

Training (training.trainer: its actions include exploration noise, and those are what it
records), `qmlp eval` (training.evaluate.run_episodes) and the policy node (qmlp_ros:
reset at each episode's first observation) all build x_t with `ObsHistory`, so a policy
sees the same input wherever it runs. The actions recorded are the ones the policy sent,
not the ones the simulator applied: a robot's controller cannot know those either.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from .arch import history_input_dim


class ObsHistory:
    """The input x_t of a history-K policy, kept up to date step by step (one per episode stream)."""

    def __init__(self, obs_dim: int, act_dim: int, k: int, action_fill) -> None:
        if int(k) != k or k < 1:
            raise ValueError(f"obs_history must be an integer >= 1, got {k!r}")
        self.obs_dim, self.act_dim, self.k = int(obs_dim), int(act_dim), int(k)
        self.fill = np.asarray(action_fill, np.float64).reshape(self.act_dim)
        self.input_dim = history_input_dim(self.obs_dim, self.act_dim, self.k)
        self._x = np.zeros(self.input_dim)
        self.started = False

    def start(self, obs) -> np.ndarray:
        """An episode's first observation: the history is that observation K times and the fill actions."""
        o = np.asarray(obs, np.float64).reshape(self.obs_dim)
        if self.k == 1:
            self.started = True
            return o.copy()
        n = self.k * self.obs_dim
        self._x[:n] = np.tile(o, self.k)
        self._x[n:] = np.tile(self.fill, self.k - 1)
        self.started = True
        return self._x.copy()

    def step(self, action, obs) -> np.ndarray:
        """After sending `action`, the next observation `obs`: the input for it."""
        o = np.asarray(obs, np.float64).reshape(self.obs_dim)
        if self.k == 1:
            return o.copy()
        if not self.started:
            raise RuntimeError("ObsHistory.step before start: call start(obs) at the episode's first observation")
        x, N, A, n = self._x, self.obs_dim, self.act_dim, self.k * self.obs_dim
        x[N:n] = x[: n - N].copy()  # older observations move one slot back
        x[:N] = o
        if self.k > 2:
            x[n + A:] = x[n: -A].copy()
        x[n: n + A] = np.asarray(action, np.float64).reshape(A)
        return x.copy()


class HistoryActor:
    """`actor(obs) -> action` with the history kept inside: call `reset()` at each episode's start.

    Wraps any `input -> action` callable (NumpyActor, OnnxActor); the first call after a reset
    starts the history from that observation. Observations and inputs are float32 as the
    actor takes them.
    """

    def __init__(self, actor: Callable[[np.ndarray], np.ndarray], obs_dim: int, act_dim: int, k: int,
                 action_fill) -> None:
        self.actor = actor
        self.history = ObsHistory(obs_dim, act_dim, k, action_fill)
        self.obs_dim, self.act_dim, self.k = obs_dim, act_dim, k
        self._last: np.ndarray | None = None

    def reset(self) -> None:
        """A new episode: the next observation starts the history again."""
        self._last = None

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        x = self.history.start(obs) if self._last is None else self.history.step(self._last, obs)
        action = np.asarray(self.actor(x.astype(np.float32)))
        self._last = action
        return action


def with_history(actor: Callable[[np.ndarray], np.ndarray], spec, action_low, action_high):
    """`actor` as a policy of `spec.obs_history` K: the actor itself for K = 1, else a HistoryActor."""
    if spec.obs_history == 1:
        return actor
    fill = (np.asarray(action_low, np.float64) + np.asarray(action_high, np.float64)) / 2
    return HistoryActor(actor, spec.obs_dim, spec.act_dim, spec.obs_history, fill)


def reset_policy(act) -> None:
    """Start a new episode for a policy that keeps a history (anything with `reset()`); others need nothing."""
    reset = getattr(act, "reset", None)
    if callable(reset):
        reset()

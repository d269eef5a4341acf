"""TD-FALCON's sense-act-learn cycle on buffers it owns: one call per decision.

:class:`FalconCycle` is the lean single-stream loop of the paper (Table 1): observe, learn
the transition just made, choose the next action. The caller writes the observation,
reward and terminated flag into the cycle's own tensors and calls :meth:`FalconCycle.step`;
the chosen action and its Q values come back in the cycle's tensors. Nothing is allocated
or re-validated per call (the buffers' dtype, device and layout are the cycle's own), so on
the numba backend a decision is one kernel call, about a third of
:meth:`TDFalcon.update_and_act`'s cost at small networks (docs/performance.md).

Exactly the same decisions as the public calls: ``step()`` is
``update_and_act(state, action, reward, obs, terminated, next_action_mask=mask,
active=active, q_values=q, epsilon=epsilon)`` with the previous call's state, action and Q
values, ``begin()`` is ``act(obs, epsilon, mask)``, ``learn()`` is ``update(...)``. The same
random draws in the same order, too: the numba path draws its uniforms many decisions at a
time under a generator lease (:meth:`FusionART.lease_generator`), and any other use of the
generator (another call, a checkpoint) first rewinds it to where one draw per call would
have left it. Bad values (a NaN observation, a reward outside ``q_range``, an action out of
range, an all-false mask) raise the public calls' errors.

A Gymnasium loop::

    cycle = falcon.cycle(epsilon=0.1)
    obs, _ = env.reset(seed=0)
    cycle.obs[0] = torch.as_tensor(obs)
    action = cycle.begin()
    while True:
        obs, reward, terminated, truncated, _ = env.step(int(action))
        cycle.obs[0], cycle.reward[0], cycle.terminated[0] = torch.as_tensor(obs), reward, terminated
        if terminated or truncated:
            cycle.learn()  # the last transition; then a new episode
            obs, _ = env.reset()
            cycle.obs[0] = torch.as_tensor(obs)
            action = cycle.begin()
        else:
            action = cycle.step()
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

if TYPE_CHECKING:
    from torchrl_falcon.td_falcon import TDFalcon, TDUpdate

_ALIGN = 64  # bytes: each buffer starts on its own cache line


class FalconCycle:
    """The sense-act-learn cycle of a :class:`~torchrl_falcon.td_falcon.TDFalcon` on owned buffers.

    One stream per network: ``obs`` ``[N, state_dim]`` (the state reached; features in
    ``[0, 1]``), ``reward`` ``[N]``, ``terminated`` ``[N]`` bool, and with ``action_mask=True``
    ``mask`` ``[N, n_actions]`` bool (the feasible actions at ``obs``), with ``active=True``
    ``active`` ``[N]`` bool (the networks that learn this step; all by default). Write them in
    place (``cycle.obs[:] = ...``, or through ``cycle.obs.numpy()``, which shares the memory);
    the attributes cannot be rebound. ``action`` ``[N]`` and ``q_values`` ``[N, n_actions]``
    hold the last choice; they are overwritten by the next call (clone to keep them). Writing
    ``action`` before :meth:`step` or :meth:`learn` makes that the action learned (e.g. the
    action actually taken).

    Calls: :meth:`begin` (act at ``obs``: an episode's first decision), :meth:`step` (learn
    the transition from the previous ``obs`` with ``action``, ``reward``, ``terminated``, then
    act at the new ``obs``), :meth:`learn` (learn only: an episode's last transition, ended or
    truncated). :attr:`last_update` is the last learning call's
    :class:`~torchrl_falcon.td_falcon.TDUpdate`. Q-learning and bounded Q-learning run as one
    fused call; SARSA rules run :meth:`TDFalcon.act` then :meth:`TDFalcon.update` (they need
    the next action to learn). Networks frozen by :meth:`TDFalcon.freeze_networks` learn
    nothing, as in every update.

    ``epsilon``: the exploration rate, one float or one per network (settable: decay it
    between episodes). ``pool_decisions``: decisions per random draw on the numba backend
    (the stream is the same for any value). Use as a context manager or call :meth:`close`
    to hand the generator back at once (it is also handed back at its next other use).
    """

    def __init__(
        self,
        falcon: TDFalcon,
        epsilon: float | Sequence[float] | torch.Tensor = 0.0,
        *,
        action_mask: bool = False,
        active: bool = False,
        pool_decisions: int = 64,
    ) -> None:
        if not (isinstance(pool_decisions, int) and pool_decisions >= 1):
            raise ValueError(f"pool_decisions must be a positive int, got {pool_decisions!r}")
        self.falcon = falcon
        n, d, a = falcon.n_networks, falcon.state_dim, falcon.n_actions
        weight = falcon.art.weight
        self.dtype, self.device = weight.dtype, weight.device
        # One block for every buffer: moving its memory (share_memory_() on any of them moves
        # the storage they all view) is one address to check per call.
        fsize = torch.empty((), dtype=self.dtype).element_size()
        layout = [("_state", (n, d), self.dtype, fsize), ("_obs", (n, d), self.dtype, fsize), ("_reward", (n,), self.dtype, fsize),
                  ("_q", (n, a), self.dtype, fsize), ("_action", (n,), torch.long, 8), ("_terminated", (n,), torch.bool, 1),
                  ("_mask", (n, a), torch.bool, 1), ("_active", (n,), torch.bool, 1)]
        offsets, o = [], 0
        for _name, shape, _dt, size in layout:
            offsets.append(o)
            o += -(-int(np.prod(shape)) * size // _ALIGN) * _ALIGN
        self._block = torch.zeros(o, dtype=torch.uint8, device=self.device)
        for (name, shape, dt, size), off in zip(layout, offsets, strict=True):
            view = self._block[off : off + int(np.prod(shape)) * size].view(dt).view(shape)
            object.__setattr__(self, name, view)
        self._mask.fill_(True)
        self._active.fill_(True)
        self._use_mask, self._use_active = bool(action_mask), bool(active)
        self._eps = np.zeros(n, dtype=np.float32)  # the kernels' per-network epsilon
        self._eps_arg: float | torch.Tensor = 0.0  # the public calls' epsilon
        self.epsilon = epsilon
        self._pool_decisions = pool_decisions
        self._sarsa = falcon.spec.sarsa
        self._backend: Any = None
        self._calls: Any = None
        self._ptr = -1
        self._fast = falcon.fast_backend  # (bound methods: read once, called per decision)
        self._ptr_now = self._block.data_ptr
        self._last: Any = None  # the last TDUpdate, or the binding whose arrays hold it (_last_raw)
        self._last_raw = False
        self._began = False

    # ------------------------------------------------------------------ buffers
    obs = property(lambda self: self._obs, doc="``[N, state_dim]``: the state reached (write it before each call).")
    reward = property(lambda self: self._reward, doc="``[N]``: the reward of the transition to ``obs``.")
    terminated = property(lambda self: self._terminated, doc="``[N]`` bool: ``obs`` ends the episode.")
    action = property(lambda self: self._action, doc="``[N]`` long: the action chosen at the last ``obs``.")
    q_values = property(lambda self: self._q, doc="``[N, n_actions]``: the Q values of ``action``'s choice.")

    @property
    def mask(self) -> torch.Tensor:
        """``[N, n_actions]`` bool: the feasible actions at ``obs`` (``action_mask=True`` only)."""
        if not self._use_mask:
            raise AttributeError("this FalconCycle was made without action_mask=True: it has no mask buffer")
        return self._mask

    @property
    def active(self) -> torch.Tensor:
        """``[N]`` bool: the networks that learn at the next call (``active=True`` only)."""
        if not self._use_active:
            raise AttributeError("this FalconCycle was made without active=True: it has no active buffer")
        return self._active

    @property
    def epsilon(self) -> float | torch.Tensor:
        """The exploration rate (a float, or ``[N]`` per network)."""
        return self._eps_arg

    @epsilon.setter
    def epsilon(self, value: float | Sequence[float] | torch.Tensor) -> None:
        n = self.falcon.n_networks
        if isinstance(value, (int, float)) and not isinstance(value, bool):
            if not 0.0 <= float(value) <= 1.0:  # (NaN fails too)
                raise ValueError(f"epsilon must lie in [0, 1], got {value!r}")
            self._eps[:] = float(value)
            self._eps_arg = float(value)
            return
        eps = torch.as_tensor(value, dtype=torch.float32).detach().cpu()
        if eps.shape != (n,):
            raise ValueError(f"epsilon must be a float or {n} floats (one per network), got shape {tuple(eps.shape)}")
        if not bool(((eps >= 0) & (eps <= 1)).all()):
            raise ValueError(f"epsilon must lie in [0, 1] (NaN is not), got {eps.tolist()}")
        self._eps[:] = eps.numpy()
        self._eps_arg = eps.to(self.device)

    # ------------------------------------------------------------------ calls
    def begin(self, obs: Any = None) -> torch.Tensor:
        """Act at ``obs`` (written first if given): an episode's first decision. Returns :attr:`action`."""
        if obs is not None:
            self._write(obs, None, None)
        calls = self._bound()
        if calls is None or calls.call(0) != 0:  # 0: OK
            self._act()
            self._state.copy_(self._obs)
        self._began = True
        return self._action

    def step(self, obs: Any = None, reward: Any = None, terminated: Any = None) -> torch.Tensor:
        """Learn the transition to ``obs`` (with the previous state, :attr:`action`, :attr:`reward`,
        :attr:`terminated`), then act at ``obs``. Arguments given are written into the buffers
        first. Returns :attr:`action`."""
        if obs is not None or reward is not None or terminated is not None:
            self._write(obs, reward, terminated)
        # The binding serves while the module's backend, the buffers' memory and the frozen set are
        # the ones it was made for (a few attribute reads: a decision costs ~10 us here).
        calls = self._calls
        if (calls is not None and self._began and self._fast() is self._backend and self._ptr_now() == self._ptr
                and not self.falcon.any_frozen):
            st = calls.call(1)
            if st == 8:  # ACTED + OK
                self._last_raw = True
                return self._action
        else:
            calls = self._bound() if self._began else None  # (before begin(): the public calls' error)
            st = -1 if calls is None else calls.call(1)
            if st == 8:
                self._last_raw = True
                return self._action
        if st == 9:  # learned; the act refused (bad input): the public act raises
            self._last, self._last_raw = calls.update(), False
            self._act()
            self._state.copy_(self._obs)
            return self._action
        self._general_step()
        return self._action

    def learn(self, obs: torch.Tensor | None = None, reward: Any = None, terminated: Any = None) -> TDUpdate:
        """Learn the transition to ``obs`` and act no more (an episode's last step). Returns its update."""
        self._write(obs, reward, terminated)
        calls = self._bound() if self._began else None
        if calls is not None and calls.call(2) == 0:
            self._last, self._last_raw = calls.update(), False
        else:
            self._check_began()
            self._last, self._last_raw = self.falcon.update(
                self._state, self._action, self._reward, self._obs, self._terminated, next_action_mask=self._mask_arg(),
                active=self._active_arg(), q_values=self._q), False
        self._began = False  # the episode is over: the next call is begin()
        return self._last

    @property
    def last_update(self) -> TDUpdate | None:
        """The last learning call's update (None before the first)."""
        if self._last_raw:
            self._last, self._last_raw = self._calls.update(), False  # the binding's arrays, copied once
        return self._last

    def close(self) -> None:
        """Hand the generator back now (rewound to where one draw per call would have left it)."""
        if self._calls is not None:
            self._calls.release()

    def __enter__(self) -> FalconCycle:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # ------------------------------------------------------------------ internals
    def _write(self, obs: Any, reward: Any, terminated: Any) -> None:
        if obs is not None:
            self._obs.copy_(torch.as_tensor(obs).reshape(self._obs.shape))
        if reward is not None:
            self._reward.copy_(torch.as_tensor(reward).reshape(self._reward.shape))
        if terminated is not None:
            self._terminated.copy_(torch.as_tensor(terminated).reshape(self._terminated.shape))

    def _bound(self) -> Any:
        """The numba backend's calls on these buffers, or None (the public calls serve)."""
        falcon = self.falcon
        backend = falcon.fast_backend()
        if backend is self._backend and self._block.data_ptr() == self._ptr and not falcon.any_frozen:
            return self._calls
        if self._sarsa or falcon.any_frozen:
            return None
        weight = falcon.art.weight
        if weight.dtype is not self.dtype or weight.device != self.device:
            raise RuntimeError(
                f"this FalconCycle's buffers are {self.dtype} on {self.device} but its TDFalcon now holds {weight.dtype} on "
                f"{weight.device} (converted after the cycle was made): make a new cycle, falcon.cycle(...)"
            )
        if self._calls is not None:
            if self._last_raw:  # the old binding's arrays hold the last update
                self._last, self._last_raw = self._calls.update(), False
            self._calls.release()
        self._backend, self._ptr = backend, self._ptr_now()
        self._calls = None if backend is None else backend.bind_stepper(
            self._state, self._obs, self._action, self._reward, self._terminated, self._mask if self._use_mask else None,
            self._active if self._use_active else None, self._q, self._eps, self._pool_decisions)
        return self._calls

    def _mask_arg(self) -> torch.Tensor | None:
        return self._mask if self._use_mask else None

    def _active_arg(self) -> torch.Tensor | None:
        return self._active if self._use_active else None

    def _check_began(self) -> None:
        if not self._began:
            raise RuntimeError("FalconCycle.step/learn before begin(): write the first observation and call begin() first")

    def _act(self) -> None:
        action, q = self.falcon.act(self._obs, self._eps_arg, self._mask_arg())
        self._action.copy_(action)
        self._q.copy_(q)

    def _general_step(self) -> None:
        self._check_began()
        falcon, mask, active = self.falcon, self._mask_arg(), self._active_arg()
        if self._sarsa:  # the next action first: SARSA learns Q(s', a')
            next_action, next_q = falcon.act(self._obs, self._eps_arg, mask)
            self._last = falcon.update(self._state, self._action, self._reward, self._obs, self._terminated, active=active,
                                       q_values=self._q, next_action=next_action)
        else:
            self._last, next_action, next_q = falcon.update_and_act(
                self._state, self._action, self._reward, self._obs, self._terminated, next_action_mask=mask, active=active,
                q_values=self._q, epsilon=self._eps_arg)
        self._last_raw = False
        self._action.copy_(next_action)
        self._q.copy_(next_q)
        self._state.copy_(self._obs)

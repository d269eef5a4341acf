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
range, an all-false mask) raise the public calls' errors, having learned nothing and used no
random draw (the generator is where it was). One refinement: the Q values of the
last act are the next update's Q(state, .) unless the network changed in between (another
writer, a ``load_state_dict``: FusionART's cache key moved), when the update computes them from
the current network (``q_values=None``).

Networks whose episodes end at different times (N > 1): ``learn()`` (every network's transition,
with its ``terminated`` flag), write the first observations of the networks that ended into
``obs`` (the others keep theirs), ``begin()``: exactly ``update_and_act(..., act_state=...)``.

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

import numbers
from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from torchrl_falcon.fusion_art import REFUSALS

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

    Calls: :meth:`begin` (act at ``obs``: an episode's first decision; clears ``terminated``),
    :meth:`step` (learn the transition from the previous ``obs`` with ``action``, ``reward``,
    ``terminated``, then act at the new ``obs``), :meth:`learn` (learn only: an episode's last
    transition, ended or truncated; :meth:`begin` comes next). :attr:`last_update` is the last
    learning call's :class:`~torchrl_falcon.td_falcon.TDUpdate`. Q-learning and bounded
    Q-learning with ``per_action`` selection run as one fused call on the numba backend;
    everything else runs the public calls (SARSA rules act first, then learn: they need the next
    action; their :meth:`learn` acts at ``obs`` too). Networks frozen by
    :meth:`TDFalcon.freeze_networks` learn nothing, as in every update.

    ``epsilon``: the exploration rate, one number or one per network (settable: decay it
    between episodes). ``pool_decisions``: decisions per random draw on the numba backend (the
    stream is the same for any value; the pool holds at most ~1M uniforms). The cycle hands the
    generator back at its next other use through ``falcon.generator`` (keep no handle of it
    across cycle calls), or now with :meth:`close` or at the end of a ``with`` block. A cycle
    is bound to its module's memory: it cannot be copied or pickled (make a new one).

    Args:
        falcon: the :class:`~torchrl_falcon.td_falcon.TDFalcon` that acts and learns.
        epsilon: the exploration rate in [0, 1]: one number, or one per network.
        action_mask: keep a ``mask`` buffer (the feasible actions at ``obs``).
        active: keep an ``active`` buffer (the networks that learn).
        pool_decisions: decisions per random draw on the numba backend (a positive int).

    Raises:
        ValueError: a bad ``epsilon`` or ``pool_decisions``.

    Examples:
        Two networks, each its own stream; one episode of two decisions:

        >>> import torch
        >>> from torchrl_falcon import FalconCycle, TDFalcon
        >>> falcon = TDFalcon(state_dim=2, n_actions=3, n_networks=2, seed=0)
        >>> cycle = FalconCycle(falcon, epsilon=0.0)
        >>> cycle.obs.shape, cycle.reward.shape, cycle.q_values.shape
        (torch.Size([2, 2]), torch.Size([2]), torch.Size([2, 3]))
        >>> cycle.obs[:] = torch.tensor([[0.2, 0.8], [0.6, 0.4]])
        >>> cycle.begin()  # act at obs: the actions (the cycle's action buffer)
        tensor([1, 2])
        >>> cycle.obs[:] = torch.tensor([[0.3, 0.7], [0.5, 0.5]])
        >>> cycle.reward[:], cycle.terminated[:] = torch.tensor([1.0, 0.0]), True
        >>> update = cycle.learn()  # the episode's last transition
        >>> update.target, falcon.num_nodes
        (tensor([0.5000, 0.0000]), tensor([1, 1]))
        >>> cycle.close()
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
        if type(pool_decisions) is not int or pool_decisions < 1:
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
            setattr(self, name, self._block[off : off + int(np.prod(shape)) * size].view(dt).view(shape))
        self._mask.fill_(True)
        self._active.fill_(True)
        self._use_mask, self._use_active = bool(action_mask), bool(active)
        self._eps = np.zeros(n, dtype=np.float32)  # the kernels' per-network epsilon
        self._eps_arg: float | torch.Tensor = 0.0  # the public calls' epsilon
        self.epsilon = epsilon
        per_decision = n * a + n + 2 + 2
        self._pool_decisions = max(1, min(pool_decisions, (1 << 20) // per_decision))
        # The fused call: Q-learning rules (SARSA learns Q(s', a'): act first) and epsilon-greedy per action.
        # (A rule the kernels lack has no numba backend, so never a binding: the public calls serve it.)
        rule = falcon.rule
        self._fusable = not rule.needs_next_action and falcon.config.action_selection == "per_action"
        self._sarsa = rule.needs_next_action
        self._policy_rule = rule.needs_policy  # the update reads the policy's epsilon at s' (expected SARSA)
        self._backend: Any = None
        self._calls: Any = None  # the binding (kept while the public calls serve, e.g. frozen networks)
        self._serving: Any = None  # the binding, or None: the public calls serve (at this epoch and block)
        self._epoch = -1  # falcon.serving_epoch at the last check
        self._ptr = -1
        self._fast = falcon.fast_backend  # (a bound method: read once)
        self._last: Any = None  # the last TDUpdate, or (_last_raw) the binding's arrays hold it
        self._last_raw = False
        self._q_key: Any = None  # the cache key the Q buffer was computed at (general path)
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
        if isinstance(value, numbers.Real) or (np.ndim(value) == 0 and not isinstance(value, (str, bytes))):
            try:
                v = float(value)
            except (TypeError, ValueError) as exc:
                raise ValueError(f"epsilon must be a number in [0, 1] or {n} of them, got {value!r}") from exc
            if isinstance(value, bool) or not 0.0 <= v <= 1.0:  # (NaN fails too)
                raise ValueError(f"epsilon must lie in [0, 1], got {value!r}")
            self._eps[:] = v
            self._eps_arg = v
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
        """Act at ``obs`` (written first if given): an episode's first decision. Clears
        ``terminated``. Returns :attr:`action`."""
        self._began = False
        self._terminated.fill_(False)
        if obs is not None:
            self._write(obs, None, None)
        calls = self._bound()
        # (call(0) != 0: refused, no draw used; the public act raises and puts its own draws back)
        if calls is None or calls.call(0) != 0:
            self._act(self.falcon.act)
        self._began = True
        return self._action

    def step(self, obs: Any = None, reward: Any = None, terminated: Any = None) -> torch.Tensor:
        """Learn the transition to ``obs`` (with the previous state, :attr:`action`, :attr:`reward`,
        :attr:`terminated`), then act at ``obs``. Arguments given are written into the buffers
        first. Returns :attr:`action`."""
        if obs is not None or reward is not None or terminated is not None:
            self._write(obs, reward, terminated)
        # The binding serves while the module's backend and frozen set (its serving epoch) and the
        # buffers' memory are the ones it was checked at (two reads: a decision costs ~10 us here).
        calls = self._serving
        if calls is not None and self._began and self.falcon.serving_epoch == self._epoch and self._block.data_ptr() == self._ptr:
            st = calls.call(1)
        else:
            calls = self._bound() if self._began else None  # (before begin(): the public calls' error)
            st = -1 if calls is None else calls.call(1)
        if st == 8:  # ACTED + OK
            self._last_raw = True
            return self._action
        if st == 9:  # learned; the act refused (the kernel checks the act first: not expected): the public act raises
            self._last, self._last_raw = calls.update(), False
            self._act(self.falcon.act)
            return self._action
        self._general_step()
        return self._action

    def learn(self, obs: Any = None, reward: Any = None, terminated: Any = None) -> TDUpdate:
        """Learn the transition to ``obs`` and act no more (an episode's last step; :meth:`begin`
        comes next). Returns its update."""
        self._write(obs, reward, terminated)
        if not self._began:
            raise RuntimeError("FalconCycle.learn before begin(): write the first observation and call begin() first")
        calls = self._bound()
        if calls is not None and calls.call(2) == 0:
            self._last, self._last_raw = calls.update(), False
        else:
            falcon = self.falcon
            next_action = None
            saved = falcon.generator.get_state() if self._sarsa else None
            try:
                if self._sarsa:  # SARSA's update reads Q(s', a'): the next action is drawn first, as in the two calls
                    next_action, _ = falcon.act(self._obs, self._eps_arg, self._mask_arg())
                self._last = falcon.update(self._state, self._action, self._reward, self._obs, self._terminated,
                                           next_action_mask=None if self._sarsa else self._mask_arg(), active=self._active_arg(),
                                           q_values=self._q_arg(), next_action=next_action,
                                           next_epsilon=self._eps_arg if self._policy_rule else None)
            except REFUSALS:
                if saved is not None:  # a refused update: the act's draws go back too (nothing happened)
                    falcon.generator.set_state(saved)
                raise
            self._last_raw = False
            self._q_key = None  # the Q buffer is the state's, not obs's: the next act replaces it
            if self._calls is not None:
                self._calls.adopt(None)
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

    def __reduce_ex__(self, protocol: Any) -> Any:
        raise TypeError(
            "a FalconCycle is bound to its TDFalcon's memory (its kernels hold raw addresses): it cannot be copied "
            "or pickled; copy the TDFalcon and make a new cycle, falcon.cycle(...)"
        )

    # ------------------------------------------------------------------ internals
    def _write(self, obs: Any, reward: Any, terminated: Any) -> None:
        for name, value, buf in (("obs", obs, self._obs), ("reward", reward, self._reward),
                                 ("terminated", terminated, self._terminated)):
            if value is None:
                continue
            t = torch.as_tensor(value)
            if t.numel() == buf.numel():
                buf.copy_(t.reshape(buf.shape))
            elif t.dim() == 0:
                buf.copy_(t)  # one value for every network
            else:
                raise ValueError(f"FalconCycle {name}: expected {tuple(buf.shape)} ({buf.numel()} values), got shape {tuple(t.shape)}")

    def _bound(self) -> Any:
        """The numba backend's calls on these buffers, or None (the public calls serve)."""
        falcon = self.falcon
        if falcon.serving_epoch == self._epoch and self._block.data_ptr() == self._ptr:
            return self._serving
        backend = self._fast()  # (building it bumps the epoch)
        self._epoch = falcon.serving_epoch
        self._serving = None
        if backend is self._backend and self._block.data_ptr() == self._ptr and not falcon.any_frozen:
            self._serving = self._calls
            return self._calls
        if not self._fusable or falcon.any_frozen:
            return None
        weight = falcon.art.weight
        if weight.dtype is not self.dtype or weight.device != self.device:
            raise RuntimeError(
                f"this FalconCycle's buffers are {self.dtype} on {self.device} but its TDFalcon now holds {weight.dtype} on "
                f"{weight.device} (converted after the cycle was made): make a new cycle, falcon.cycle(...)"
            )
        q_key = self._q_key
        if self._calls is not None:
            if self._last_raw:  # the old binding's arrays hold the last update
                self._last, self._last_raw = self._calls.update(), False
            q_key = self._calls.last_key()  # (kept by adopt when the public calls wrote the Q buffer)
            self._calls.release()
        self._backend, self._ptr = backend, self._block.data_ptr()
        self._calls = None if backend is None else backend.bind_cycle(
            self._state, self._obs, self._action, self._reward, self._terminated, self._mask if self._use_mask else None,
            self._active if self._use_active else None, self._q, self._eps, self._pool_decisions, q_key=q_key)
        self._serving = self._calls
        return self._calls

    def _mask_arg(self) -> torch.Tensor | None:
        return self._mask if self._use_mask else None

    def _active_arg(self) -> torch.Tensor | None:
        return self._active if self._use_active else None

    def _q_arg(self) -> torch.Tensor | None:
        """The Q buffer as the update's Q(state, .), unless the network changed since it was computed."""
        key = self._q_key if self._calls is None else self._calls.last_key()  # (the binding's, kept by adopt)
        return self._q if key is not None and key == self.falcon.art.cache_key() else None

    def _act(self, act: Any) -> None:
        action, q = act(self._obs, self._eps_arg, self._mask_arg())
        self._action.copy_(action)
        self._q.copy_(q)
        self._state.copy_(self._obs)
        self._q_key = self.falcon.art.cache_key()
        if self._calls is not None:
            self._calls.adopt(self._q_key)  # the binding's next update takes these Q values only at this key

    def _general_step(self) -> None:
        if not self._began:
            raise RuntimeError("FalconCycle.step before begin(): write the first observation and call begin() first")
        falcon, mask, active = self.falcon, self._mask_arg(), self._active_arg()
        q = self._q_arg()
        if self._sarsa:  # the next action first: SARSA learns Q(s', a')
            saved = falcon.generator.get_state()
            try:
                next_action, next_q = falcon.act(self._obs, self._eps_arg, mask)
                self._last = falcon.update(self._state, self._action, self._reward, self._obs, self._terminated, active=active,
                                           q_values=q, next_action=next_action)
            except REFUSALS:  # a refused update: the act's draws go back too (nothing happened)
                falcon.generator.set_state(saved)
                raise
        else:
            self._last, next_action, next_q = falcon.update_and_act(
                self._state, self._action, self._reward, self._obs, self._terminated, next_action_mask=mask, active=active,
                q_values=q, epsilon=self._eps_arg)
        self._last_raw = False
        self._action.copy_(next_action)
        self._q.copy_(next_q)
        self._state.copy_(self._obs)
        self._q_key = falcon.art.cache_key()
        if self._calls is not None:
            self._calls.adopt(self._q_key)

"""Agent behaviour that mutation testing showed untested (see docs/mutants.md): the device and fast-path choices,
what the constructor builds and compiles (with which options, on which device), the world-model and policy losses
term by term, gradient clipping and the target EMA, data-parallel updates in a one-process gloo group, the
non-finite flags, state round trips, and warm_up (calls, shapes, and that it leaves no trace).

Expected values are written out by hand or computed by an independent formula (the soft cross-entropy, two-hot
targets, numpy's percentiles); ``torch.compile`` is replaced by a recording fake, so nothing is compiled here.
"""

from __future__ import annotations

import contextlib
import copy
import logging
import math
import socket

import numpy as np
import pytest
import torch
import torch.distributed as tdist
from torch import nn

from tdmpc2 import agent as agent_mod
from tdmpc2.agent import NONFINITE_KEYS, TDMPC2, Batch, cpu_has_bf16, is_episodic, resolve_device, resolve_fast_path
from tdmpc2.config import parse_overrides
from tdmpc2.distributed import Dist
from tdmpc2.envs import EnvSpec
from tdmpc2.nn import EnsembleLinear, NormedLinear

from .conftest import tiny_overrides

CPU, GPU, META = torch.device("cpu"), torch.device("cuda"), torch.device("meta")
H, B, A, OBS = 3, 8, 2, 5
SPEC = EnvSpec(task="cartpole-balance", domain="dmcontrol", obs_shape=(OBS,), action_dim=A, episode_length=500)
EP_SPEC = EnvSpec(task="cartpole-balance", domain="dmcontrol", obs_shape=(OBS,), action_dim=A, episode_length=500,
                  can_terminate=True)
# Two tasks: both action dims in use with 500-step episodes (gamma 0.99), one of two with 100 (gamma 0.95).
MT_SPEC = EnvSpec(task="mt30", domain="multitask", obs_shape=(OBS,), action_dim=A, episode_length=500,
                  tasks=("a", "b"), action_dims=(2, 1), episode_lengths=(500, 100))


def cfg(**over):
    return parse_overrides(tiny_overrides(**over))


def make(spec=SPEC, device=None, seed=0, loud=True, **over):
    """A tiny agent; ``loud``: non-zero reward/Q/termination output layers, so that every head predicts values of
    its own and the Q range exceeds 1 (the running scale then moves off its floor)."""
    if spec.multitask:
        over.setdefault("task", "mt30")
    torch.manual_seed(seed)
    agent = TDMPC2(cfg(**over), spec, device=device)
    if loud:
        m = agent.model
        with torch.no_grad():
            nn.init.normal_(m.reward[-1].weight, std=0.5)
            nn.init.normal_(m.Qs.layers[-1].weight, std=3.0)
            m.target_Qs.load_state_dict(m.Qs.state_dict())
            nn.init.normal_(m.target_Qs.layers[-1].weight, std=3.0)
            if m.termination is not None:
                nn.init.normal_(m.termination[-1].weight, std=0.5)
    return agent


def batch(seed=1, task=None, obs_nan=False):
    g = torch.Generator().manual_seed(seed)
    b = Batch(obs=torch.randn(H + 1, B, OBS, generator=g), action=torch.rand(H, B, A, generator=g) * 2 - 1,
              reward=torch.rand(H, B, 1, generator=g) * 4 - 2, terminated=torch.zeros(H, B, 1), task=task)
    if obs_nan:
        b.obs[0, 0, 0] = float("nan")
    return b


def decode(logits, c):
    """symexp of the softmax-expected bin value, bins evenly spaced over [vmin, vmax]."""
    bins = torch.linspace(c.vmin, c.vmax, c.num_bins)
    x = (torch.softmax(logits.float(), -1) * bins).sum(-1, keepdim=True)
    return torch.sign(x) * (torch.exp(x.abs()) - 1)


def soft_ce(logits, y, c):
    """Cross-entropy of logits (..., K) against the two-hot encoding of symlog(y) (..., 1), written out with a
    Python loop over the scalars: (..., 1)."""
    K, lo_v, hi_v = c.num_bins, c.vmin, c.vmax
    size = (hi_v - lo_v) / (K - 1)
    flat_y = y.reshape(-1).tolist()
    target = torch.zeros(len(flat_y), K)
    for i, v in enumerate(flat_y):
        s = min(max(math.copysign(math.log1p(abs(v)), v), lo_v), hi_v)
        pos = (s - lo_v) / size
        k = min(math.floor(pos), K - 1)
        w = pos - k
        target[i, k] += 1 - w
        target[i, (k + 1) % K] += w
    target = target.view(*y.shape[:-1], K)
    return -(target * torch.log_softmax(logits.float(), -1)).sum(-1, keepdim=True)


@pytest.fixture
def compiled(monkeypatch):
    """torch.compile replaced by a recorder: [(fn, kwargs)], each returning a wrapper that runs fn eagerly."""
    calls = []

    def fake_compile(fn, **kwargs):
        calls.append((fn, kwargs))

        def run(*a, **k):
            return fn(*a, **k)

        run.fn = fn
        return run

    monkeypatch.setattr(torch, "compile", fake_compile)
    return calls


# -- Batch.to, devices and fast paths ---------------------------------------------------------------------------
class _Movable:
    def __init__(self, name, log):
        self.name, self.log = name, log

    def to(self, *args, **kwargs):
        self.log.append((self.name, args, kwargs))
        return self.name


def test_batch_to_moves_every_field_to_the_device_without_blocking():
    log = []
    b = Batch(*(_Movable(n, log) for n in ("obs", "action", "reward", "terminated", "task")))
    out = b.to(META)
    assert (out.obs, out.action, out.reward, out.terminated, out.task) == ("obs", "action", "reward", "terminated",
                                                                         "task")
    assert log == [(n, (META,), {"non_blocking": True}) for n in ("task", "obs", "action", "reward", "terminated")]
    real = batch().to(META)
    assert all(t.device == META for t in (real.obs, real.action, real.reward, real.terminated)) and real.task is None


@pytest.mark.parametrize("cuda", [False, True])
def test_resolve_device(monkeypatch, cuda):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    assert resolve_device("auto") == (GPU if cuda else CPU)
    assert resolve_device("cpu") == CPU and resolve_device("meta") == META
    if cuda:
        assert resolve_device("cuda:1") == torch.device("cuda:1")
    else:
        with pytest.raises(RuntimeError, match=r"^device=cuda:1 was requested but CUDA is not available; use "
                                               r"device=auto or device=cpu$"):
            resolve_device("cuda:1")


@pytest.mark.parametrize("avx512_bf16,amx,want", [(False, False, False), (True, False, True), (False, True, True),
                                                  (True, True, True)])
def test_cpu_has_bf16_reads_both_cpu_flags(monkeypatch, avx512_bf16, amx, want):
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: avx512_bf16)
    monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda: amx)
    assert cpu_has_bf16() is want


def test_cpu_has_bf16_is_false_where_torch_cannot_tell(monkeypatch):
    monkeypatch.delattr(torch.cpu, "_is_amx_tile_supported")
    monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)
    assert cpu_has_bf16() is False


# device, compile, dtype, fused_kernels, cpu has bf16, kernels built, kernels vectorised -> resolved values
FAST_PATHS = [
    (CPU, None, "auto", None, True, True, True, (True, "bfloat16", True)),
    (CPU, None, "auto", None, False, True, False, (True, "float32", False)),
    (CPU, False, "auto", None, True, True, True, (False, "float32", False)),
    (CPU, True, "float32", None, True, True, True, (True, "float32", True)),
    (CPU, False, "bfloat16", True, False, True, False, (False, "bfloat16", True)),
    (CPU, False, "float32", False, False, False, False, (False, "float32", False)),
    (GPU, None, "auto", None, True, True, True, (False, "float32", False)),
    (GPU, True, "auto", None, True, True, True, (True, "float32", False)),
    (GPU, None, "auto", False, True, True, True, (False, "float32", False)),
]


@pytest.mark.parametrize("device,compile_,dtype,fused,bf16,built,vec,want", FAST_PATHS)
def test_resolve_fast_path(monkeypatch, device, compile_, dtype, fused, bf16, built, vec, want):
    monkeypatch.setattr(agent_mod, "cpu_has_bf16", lambda: bf16)
    monkeypatch.setattr(agent_mod.kernels, "available", lambda: built)
    monkeypatch.setattr(agent_mod.kernels, "vectorized", lambda: vec)
    c = cfg().replace(compile=compile_, dtype=dtype, fused_kernels=fused)
    out = resolve_fast_path(c, device)
    assert (out.compile, out.dtype, out.fused_kernels) == want
    assert all(type(v) is type(w) for v, w in zip((out.compile, out.dtype, out.fused_kernels), want, strict=True))
    assert out.replace(compile=None, dtype="auto", fused_kernels=None) == c.replace(
        compile=None, dtype="auto", fused_kernels=None)


def test_resolve_fast_path_refuses_fused_kernels_it_cannot_use(monkeypatch):
    monkeypatch.setattr(agent_mod.kernels, "available", lambda: False)
    c = cfg().replace(compile=True, dtype="float32", fused_kernels=True)
    with pytest.raises(ValueError, match=r"^fused_kernels=true is a CPU kernel; on this device use "
                                         r"fused_kernels=auto or false$"):
        resolve_fast_path(c, GPU)
    with pytest.raises(RuntimeError, match=r"^fused_kernels=true, but the C\+\+ kernels could not be built \(see "
                                           r"the warning above\)$"):
        resolve_fast_path(c, CPU)


@pytest.mark.parametrize("cuda", [False, True])
def test_resolve_fast_path_without_a_device_uses_the_configured_one(monkeypatch, cuda):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: cuda)
    monkeypatch.setattr(agent_mod, "cpu_has_bf16", lambda: False)
    monkeypatch.setattr(agent_mod.kernels, "vectorized", lambda: False)
    out = resolve_fast_path(cfg(device="auto").replace(compile=None, dtype="auto", fused_kernels=None))
    assert out.compile is (not cuda)


@pytest.mark.parametrize("episodic,can_terminate,want", [(None, True, True), (None, False, False),
                                                         (True, False, True), (False, True, False)])
def test_is_episodic(episodic, can_terminate, want):
    spec = EnvSpec(task="t", domain="dmcontrol", obs_shape=(3,), action_dim=1, episode_length=10,
                   can_terminate=can_terminate)
    assert is_episodic(cfg().replace(episodic=episodic), spec) is want


def test_embedding_renorm_note_drops_only_that_warning():
    def record(msg):
        return logging.LogRecord("torch._inductor.ir", logging.WARNING, __file__, 1, msg, None, None)

    note = agent_mod._EmbeddingRenormNote()
    assert note.filter(record("aten.embedding_renorm_ goes through the proxy executor")) is False
    assert note.filter(record("some other inductor warning")) is True


# -- construction -----------------------------------------------------------------------------------------------
def test_everything_the_agent_builds_is_on_its_device():
    """device=meta (neither CPU nor CUDA): weights, buffers, the running scale, the per-task discounts, the rho
    weights, the warm-start mean and the non-finite flags all live there; the fast paths resolve to eager float32."""
    agent = make(MT_SPEC, device=META, loud=False)
    assert agent.device == META and agent.cfg.compile is False and agent.cfg.fused_kernels is False
    tensors = [*agent.model.parameters(), *agent.model.buffers(), agent.scale.value, agent.discount, agent._rho,
               agent.plan_mean, agent._nonfinite]
    assert all(t.device == META for t in tensors)


def test_agent_device_comes_from_the_argument_else_the_config(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)  # device=auto would pick CUDA
    agent = TDMPC2(cfg(device="auto"), SPEC, device=CPU)
    assert agent.device == CPU
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert TDMPC2(cfg(device="cpu"), SPEC).device == CPU


def test_fast_path_is_resolved_for_the_given_device_not_the_configured_one(monkeypatch, compiled):
    """compile=auto with device=auto on a machine that claims CUDA, but the agent is built on the CPU: the CPU's
    choice (compile on) applies."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(agent_mod, "cpu_has_bf16", lambda: False)
    monkeypatch.setattr(agent_mod.kernels, "vectorized", lambda: False)
    c = cfg(device="auto").replace(compile=None, dtype="auto", fused_kernels=None)
    agent = TDMPC2(c, SPEC, device=CPU)
    assert agent.cfg.compile is True and agent.cfg.dtype == "float32" and agent.cfg.fused_kernels is False
    assert len(compiled) == 4


def test_constructor_state_values():
    agent = make(MT_SPEC, loud=False, rho=0.6, horizon=4)
    assert agent.model.multitask and agent.model.task_dim == agent.cfg.effective_task_dim > 0
    torch.testing.assert_close(agent.model.action_masks, torch.tensor([[1.0, 1.0], [1.0, 0.0]]), rtol=0, atol=0)
    torch.testing.assert_close(agent.discount, torch.tensor([0.99, 0.95]), rtol=0, atol=1e-7)
    assert agent._rho.dtype == torch.float32
    torch.testing.assert_close(agent._rho, torch.tensor([1.0, 0.6, 0.36, 0.216, 0.1296]), rtol=1e-6, atol=0)
    assert agent.plan_mean.shape == (4, 1, A) and not agent.plan_mean.any()
    assert agent._nonfinite.dtype == torch.bool and agent._nonfinite.shape == (4,) and not agent._nonfinite.any()
    assert agent.scale.tau == agent.cfg.tau and agent.scale.value.tolist() == [1.0]
    assert agent.planner.action_dim == A and agent.planner.horizon == 4
    assert not agent.model.training and agent._dist is None and agent._compile_pending is False
    single = make(loud=False)
    assert single.discount == pytest.approx(0.99) and isinstance(single.discount, float)
    assert not single.model.multitask


def test_rho_weights_are_float32_whatever_the_default_dtype():
    """The rho^t loss weights are float32 even where torch's default dtype is float64 (an int arange alone would
    follow the default)."""
    before = torch.get_default_dtype()
    torch.set_default_dtype(torch.float64)
    try:
        agent = make(loud=False, rho=0.6)
    finally:
        torch.set_default_dtype(before)
    assert agent._rho.dtype == torch.float32
    torch.testing.assert_close(agent._rho, torch.tensor([1.0, 0.6, 0.36, 0.216]), rtol=1e-6, atol=0)


def test_optimizers_param_groups_learning_rates_and_options():
    """World model: the encoder at lr * enc_lr_scale, the other groups at lr; the policy prior its own Adam with
    eps 1e-5; both fused. Every parameter but the policy's is in the first optimizer, the policy's in the second."""
    agent = make(EP_SPEC, loud=False, lr=2e-3, enc_lr_scale=0.25)
    m = agent.model
    lrs = [g["lr"] for g in agent.optim.param_groups]
    assert lrs == pytest.approx([5e-4, 2e-3, 2e-3, 2e-3, 2e-3])  # encoder, dynamics, reward, Qs, termination
    assert agent.optim.defaults["fused"] is True and agent.optim.defaults["eps"] == 1e-8
    world = {id(p) for g in agent.optim.param_groups for p in g["params"]}
    pi = {id(p) for g in agent.pi_optim.param_groups for p in g["params"]}
    assert pi == {id(p) for p in m.pi_net.parameters()}
    assert world == {id(p) for n, p in m.named_parameters() if not n.startswith(("pi_net.", "target_Qs."))}
    (group,) = agent.pi_optim.param_groups
    assert group["lr"] == 2e-3 and group["eps"] == 1e-5 and agent.pi_optim.defaults["fused"] is True


@pytest.mark.parametrize("fused", [True, False])
def test_fused_kernel_choice_reaches_every_layer(fused):
    agent = make(loud=False, fused_kernels=str(fused).lower())
    layers = [mod for mod in agent.model.modules() if isinstance(mod, NormedLinear | EnsembleLinear)]
    assert layers and all(mod.fused is fused for mod in layers)


def test_autocast_matches_the_dtype(monkeypatch):
    """dtype=bfloat16: a CPU autocast to bfloat16 (named explicitly: here the process default is float16);
    float32: no autocast at all."""
    monkeypatch.setattr(agent_mod, "cpu_has_bf16", lambda: True)
    before = torch.get_autocast_dtype("cpu")
    torch.set_autocast_dtype("cpu", torch.float16)
    try:
        agent = make(loud=False, dtype="bfloat16")
    finally:
        torch.set_autocast_dtype("cpu", before)
    assert isinstance(agent._autocast, torch.autocast)
    assert agent._autocast.device == "cpu" and agent._autocast.fast_dtype == torch.bfloat16
    assert isinstance(make(loud=False)._autocast, contextlib.nullcontext)


LOSS_OPTS = {"dynamic": False, "options": {"cpp_wrapper": True, "fallback_random": True}}


def test_compile_on_cpu_compiles_planning_and_the_three_losses(compiled, monkeypatch):
    marks = []
    monkeypatch.setattr(torch.compiler, "cudagraph_mark_step_begin", lambda: marks.append(1))
    agent = make(compile="true")
    assert [(fn, kw) for fn, kw in compiled] == [
        (agent.planner.plan, {"dynamic": False, "options": {"cpp_wrapper": True}}),
        (agent._model_loss, LOSS_OPTS), (agent._pi_loss, LOSS_OPTS), (agent._pi_q, LOSS_OPTS)]
    assert agent._plan_fn.fn == agent.planner.plan and agent._model_loss_fn.fn == agent._model_loss
    assert agent._pi_loss_fn.fn == agent._pi_loss and agent._pi_q_fn.fn == agent._pi_q
    assert not agent._cudagraphs
    agent.act(torch.zeros(1, OBS), t0=True)
    agent.update(batch())
    assert marks == []  # CUDA graphs only on CUDA


def test_compile_on_another_device_uses_neither_fallback_random_nor_cuda_graphs(compiled):
    agent = make(device=META, loud=False, compile="true")
    opts = {"dynamic": False, "options": {"cpp_wrapper": True}}
    assert [kw for _, kw in compiled] == [opts] * 4 and not agent._cudagraphs


def test_eager_agent_compiles_nothing(compiled):
    agent = make(loud=False)
    assert compiled == []
    assert agent._plan_fn == agent.planner.plan and agent._model_loss_fn == agent._model_loss
    assert agent._pi_loss_fn == agent._pi_loss and agent._pi_q_fn == agent._pi_q


def test_embedding_renorm_filter_is_added_once_for_multitask_cpu_compiles(compiled, monkeypatch):
    ir_log = logging.getLogger("torch._inductor.ir")
    monkeypatch.setattr(ir_log, "filters", [])
    make(loud=False, compile="true")
    make(MT_SPEC, device=META, loud=False, compile="true")
    assert ir_log.filters == []  # single task, or not on the CPU: nothing to filter
    make(MT_SPEC, loud=False, compile="true")
    make(MT_SPEC, loud=False, compile="true")
    assert len(ir_log.filters) == 1 and isinstance(ir_log.filters[0], agent_mod._EmbeddingRenormNote)


def test_the_first_compiled_call_is_announced_once(compiled, monkeypatch):
    notes = []
    monkeypatch.setattr(agent_mod, "note_once", lambda key, msg: notes.append((key, msg)))
    agent = make(compile="true")
    assert agent._compile_pending is True
    agent.act(torch.zeros(1, OBS), t0=True)
    agent.update(batch())
    agent.act(torch.zeros(1, OBS), t0=False)
    assert len(notes) == 1 and notes[0][0] == "compile"
    assert notes[0][1].startswith("compiling the planner and update, about 1-3 minutes the first time")
    assert notes[0][1].endswith("(compile=false skips it)")
    agent = make(compile="true")
    agent.update(batch())
    assert len(notes) == 2
    eager = make()
    eager.act(torch.zeros(1, OBS), t0=True)
    eager.update(batch())
    assert len(notes) == 2


# -- the world-model loss ---------------------------------------------------------------------------------------
COEFS = dict(consistency_coef=2.0, reward_coef=0.3, value_coef=0.7, termination_coef=1.5, rho=0.6)


def test_model_loss_terms_match_hand_formulas():
    """Every term of Eq. 5 from the model's parts, with an independent soft cross-entropy: the TD target
    r + gamma (1 - d) min(target Q1, Q2)(s', pi(s')), rho^t weights divided by H, the value loss averaged over
    the Q members, the termination BCE, and the coefficient-weighted total."""
    agent = make(EP_SPEC, **COEFS)
    c, m = agent.cfg, agent.model
    b = batch()
    b.terminated[1, :3] = 1
    b.terminated[2, 5:] = 1
    torch.manual_seed(11)
    loss, zs, metrics = agent._model_loss(b.obs, b.action, b.reward, b.terminated, None)
    torch.manual_seed(11)
    with torch.no_grad():
        next_z = m.encode(b.obs[1:])
        next_a, _ = m.pi(next_z)
        q_next = decode(m.q_logits(next_z, next_a, target=True), c).min(0).values
        td = b.reward + 0.99 * (1 - b.terminated) * q_next
        z = m.encode(b.obs[0])
        rollout, cons = [z], 0.0
        for t in range(H):
            z = m.next(z, b.action[t])
            rollout.append(z)
            cons += 0.6**t * ((z - next_z[t]) ** 2).mean().item()
        roll = torch.stack(rollout)
        r_ce = soft_ce(m.reward_logits(roll[:-1], b.action), b.reward, c)  # (H, B, 1)
        q_logits = m.q_logits(roll[:-1], b.action)  # (2, H, B, K)
        v_ce = torch.stack([soft_ce(q_logits[i], td, c) for i in range(2)])
        p = torch.sigmoid(m.termination_logits(roll[1:]))
        bce = -(b.terminated * torch.log(p) + (1 - b.terminated) * torch.log(1 - p)).mean().item()
    w = [0.6**t for t in range(H)]
    reward = sum(w[t] * r_ce[t].mean().item() for t in range(H)) / H
    value = sum(w[t] * v_ce[i, t].mean().item() for i in range(2) for t in range(H)) / (2 * H)
    # the per-step terms differ, so the rho weights matter
    assert len({round(r_ce[t].mean().item(), 6) for t in range(H)}) == H
    want = {"consistency_loss": cons / H, "reward_loss": reward, "value_loss": value, "termination_loss": bce}
    for k, v in want.items():
        assert metrics[k].item() == pytest.approx(v, rel=2e-5), k
    total = 2.0 * cons / H + 0.3 * reward + 1.5 * bce + 0.7 * value
    assert loss.item() == pytest.approx(total, rel=2e-5) and metrics["total_loss"].item() == pytest.approx(total,
                                                                                                         rel=2e-5)
    assert loss.requires_grad and not any(v.requires_grad for v in metrics.values())
    torch.testing.assert_close(zs, roll, rtol=1e-6, atol=1e-7)


def test_termination_metrics_from_the_last_step(monkeypatch):
    """termination_rate and F1 look at the last horizon step only, with the prediction sigmoid(logit) > 0.5: a logit
    of exactly 0 is not a predicted termination."""
    agent = make(EP_SPEC)
    logits = torch.full((H, B, 1), -5.0)
    logits[-1, :, 0] = torch.tensor([2.0, 0.0, -1.0, 3.0, 4.0, -2.0, -3.0, 1.0])  # predicted: rows 0, 3, 4, 7
    monkeypatch.setattr(agent.model, "termination_logits", lambda z, task=None: logits.clone().requires_grad_())
    b = batch()
    b.terminated[-1, :, 0] = torch.tensor([1.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # true: rows 0, 1, 4
    b.terminated[0, :, 0] = 1.0  # earlier steps are not looked at
    _, _, metrics = agent._model_loss(b.obs, b.action, b.reward, b.terminated, None)
    assert metrics["termination_rate"].item() == pytest.approx(4 / 8, abs=1e-7)
    assert metrics["termination_f1"].item() == pytest.approx(2 * 2 / (4 + 3), rel=1e-6)
    p = torch.sigmoid(logits)
    bce = -(b.terminated * torch.log(p) + (1 - b.terminated) * torch.log(1 - p)).mean().item()
    assert metrics["termination_loss"].item() == pytest.approx(bce, rel=1e-5)


def test_termination_metrics_without_predicted_or_true_terminations(monkeypatch):
    agent = make(EP_SPEC)
    monkeypatch.setattr(agent.model, "termination_logits", lambda z, task=None: torch.full((H, B, 1), -4.0))
    b = batch()
    _, _, metrics = agent._model_loss(b.obs, b.action, b.reward, b.terminated, None)
    assert metrics["termination_rate"].item() == 0.0 and metrics["termination_f1"].item() == 0.0
    assert math.copysign(1.0, metrics["termination_f1"].item()) == 1.0  # +0, not -0 (the log would print "-0")


def test_multitask_termination_head_gets_the_task_ids(monkeypatch):
    agent = make(MT_SPEC, episodic="true")
    seen = []
    real = agent.model.termination_logits
    monkeypatch.setattr(agent.model, "termination_logits", lambda z, task=None: seen.append(task) or real(z, task))
    task = torch.tensor([0, 1] * (B // 2))
    b = batch(task=task)
    agent._model_loss(b.obs, b.action, b.reward, b.terminated, task)
    assert len(seen) == 1 and torch.equal(seen[0], task)


def test_non_episodic_losses_live_on_the_batch_device():
    agent = make(device=META, loud=False)
    def z(*shape):
        return torch.zeros(*shape, device=META)

    loss, zs, metrics = agent._model_loss(z(H + 1, B, OBS), z(H, B, A), z(H, B, 1), z(H, B, 1), None)
    assert loss.device == META and zs.device == META
    assert all(v.device == META for v in metrics.values()) and set(metrics) == {
        "consistency_loss", "reward_loss", "value_loss", "termination_loss", "total_loss"}


# -- the policy loss --------------------------------------------------------------------------------------------
def test_policy_loss_scale_and_entropy_term_match_hand_formulas():
    """Q = the mean of both members at the policy's sampled actions; the running scale first moves towards the
    5-95 percentile range of Q at t=0 (numpy), then divides Q; loss = mean_t rho^t * -(mean(alpha * scaled
    entropy + Q / scale))."""
    agent = make(entropy_coef=0.5, rho=0.6, tau=0.3)
    c, m = agent.cfg, agent.model
    zs = torch.randn(H + 1, B, c.latent_dim)
    scale = torch.tensor([2.0])
    with torch.no_grad():
        torch.manual_seed(3)
        q, info = agent._pi_q(zs, None)
        torch.manual_seed(3)
        a, ref_info = m.pi(zs)
        q_ref = decode(m.q_logits(zs, a), c).mean(0)
    torch.testing.assert_close(q, q_ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(info["scaled_entropy"], ref_info["scaled_entropy"], rtol=0, atol=0)
    torch.manual_seed(3)
    loss, new_scale, metrics = agent._pi_loss(zs, None, scale)
    q0, q1 = q_ref[0, :, 0].numpy(), q_ref[1, :, 0].numpy()
    span = max(np.percentile(q0, 95) - np.percentile(q0, 5), 1.0)
    assert span > 1.5 and abs(span - (np.percentile(q1, 95) - np.percentile(q1, 5))) > 0.1
    want_scale = 2.0 + 0.3 * (span - 2.0)
    assert new_scale.item() == pytest.approx(want_scale, rel=1e-5) and scale.item() == 2.0
    se = ref_info["scaled_entropy"]
    per_step = [-(0.5 * se[t] + q_ref[t] / want_scale).mean().item() for t in range(H + 1)]
    assert len({round(x, 4) for x in per_step}) == H + 1
    want = sum(0.6**t * per_step[t] for t in range(H + 1)) / (H + 1)
    assert loss.item() == pytest.approx(want, rel=1e-5)
    assert metrics["pi_loss"].item() == pytest.approx(want, rel=1e-5) and not metrics["pi_loss"].requires_grad
    assert metrics["pi_entropy"].item() == pytest.approx(ref_info["entropy"].mean().item(), rel=1e-6)
    assert metrics["pi_scaled_entropy"].item() == pytest.approx(se.mean().item(), rel=1e-6)
    assert metrics["pi_log_std"].item() == pytest.approx(ref_info["log_std"].mean().item(), rel=1e-6)
    assert metrics["pi_saturation"].item() == pytest.approx((a.abs() > 0.99).float().mean().item(), abs=1e-7)
    assert set(metrics) == {"pi_loss", "pi_entropy", "pi_scaled_entropy", "pi_log_std", "pi_saturation"}


def test_policy_spread_metrics_count_only_the_tasks_own_action_dims():
    """In multitask the masked dims (action exactly 0, log_std 0) are left out of pi_log_std and pi_saturation."""
    agent = make()
    action = torch.tensor([[[0.995, -0.5, 0.0]], [[-1.0, 0.2, 0.0]]])  # (H+1=2, B=1, A=3), dim 2 masked
    log_std = torch.tensor([[[1.0, -1.0, 0.0]], [[2.0, 0.0, 0.0]]])
    info = {"action": action, "log_std": log_std, "entropy": torch.zeros(2, 1, 1),
            "scaled_entropy": torch.zeros(2, 1, 1)}
    agent._rho = torch.ones(2)
    _, metrics = agent._pi_objective(torch.zeros(2, 1, 1), info, torch.ones(1))
    assert metrics["pi_log_std"].item() == pytest.approx(0.5) and metrics["pi_saturation"].item() == 0.5


def test_task_discount_per_row_or_the_single_float():
    single = make(loud=False)
    assert single._task_discount(torch.tensor([0, 0]), 3) == single.discount
    assert single._task_discount(None, 2) == single.discount
    multi = make(MT_SPEC, loud=False)
    d = multi._task_discount(torch.tensor([1, 0, 1]), 3)
    assert d.shape == (3, 1, 1)
    torch.testing.assert_close(d.view(-1), torch.tensor([0.95, 0.99, 0.95]), rtol=0, atol=1e-7)
    assert multi._task_discount(None, 2) is multi.discount


# -- the update -------------------------------------------------------------------------------------------------
def _grad_norm(params):
    return math.sqrt(sum(float((p.grad.double() ** 2).sum()) for p in params if p.grad is not None))


def test_update_clips_both_gradients_and_moves_the_target_qs_by_tau(monkeypatch):
    """grad_clip_norm=0.05 binds: each optimizer steps on gradients of norm 0.05, the metrics report the norms
    before clipping; the target Qs move by tau = 0.01 (the paper's) towards the updated online Qs."""
    agent = make(grad_clip_norm=0.05)
    assert agent.cfg.tau == 0.01
    seen = {}
    for name in ("optim", "pi_optim"):
        opt = getattr(agent, name)
        real = opt.step

        def step(*a, _name=name, _opt=opt, _real=real, **k):
            seen[_name] = _grad_norm(p for g in _opt.param_groups for p in g["params"])
            return _real(*a, **k)

        monkeypatch.setattr(opt, "step", step)
    target_before = [p.clone() for p in agent.model.target_Qs.parameters()]
    moved = []
    b = batch()
    real_to = Batch.to

    def to(self, device):
        moved.append(device)
        return real_to(self, device)

    monkeypatch.setattr(Batch, "to", to)
    metrics = agent.update(b)
    assert moved == [CPU]
    assert seen["optim"] == pytest.approx(0.05, rel=1e-4) and seen["pi_optim"] == pytest.approx(0.05, rel=1e-4)
    assert metrics["grad_norm"].item() > 0.1 and metrics["pi_grad_norm"].item() > 0.1
    for before, target, online in zip(target_before, agent.model.target_Qs.parameters(),
                                      agent.model.Qs.parameters(), strict=True):
        torch.testing.assert_close(target, before + 0.01 * (online - before), rtol=1e-6, atol=1e-7)
    assert all(p.grad is None for p in agent.model.parameters())
    assert not agent.model.training


def test_update_stores_the_new_running_scale_and_reports_it(monkeypatch):
    """The scale the policy loss returns (computed from the value before the update) becomes the agent's."""
    agent = make(tau=0.3)
    agent.scale.value.fill_(2.0)
    seen = []
    real = agent._pi_loss_fn

    def pi_loss(zs, task, scale):
        seen.append(scale.item())
        out = real(zs, task, scale)
        seen.append(out[1].clone())
        return out

    monkeypatch.setattr(agent, "_pi_loss_fn", pi_loss)
    metrics = agent.update(batch())
    assert seen[0] == 2.0 and seen[1].item() != 2.0
    assert agent.scale.value.item() == seen[1].item() == metrics["pi_scale"].item()


def test_nonfinite_flags_accumulate_until_read(monkeypatch):
    """A NaN policy-loss metric in one update and an infinite total-loss metric in the next (the losses
    themselves finite): both are reported, in NONFINITE_KEYS order, at the next read, and then cleared."""
    agent = make()
    assert agent.nonfinite_updates() == []
    real_pi, real_model = agent._pi_loss_fn, agent._model_loss_fn

    def nan_pi_metric(*a):
        loss, new_scale, metrics = real_pi(*a)
        metrics["pi_loss"] = torch.tensor(float("nan"))
        return loss, new_scale, metrics

    def inf_total_metric(*a):
        loss, zs, metrics = real_model(*a)
        metrics["total_loss"] = torch.tensor(float("inf"))
        return loss, zs, metrics

    monkeypatch.setattr(agent, "_pi_loss_fn", nan_pi_metric)
    agent.update(batch())
    monkeypatch.setattr(agent, "_pi_loss_fn", real_pi)
    monkeypatch.setattr(agent, "_model_loss_fn", inf_total_metric)
    agent.update(batch(seed=2))
    monkeypatch.setattr(agent, "_model_loss_fn", real_model)
    agent.update(batch(seed=3))  # finite: the earlier flags stay
    assert agent.nonfinite_updates() == ["total_loss", "pi_loss"]
    assert agent.nonfinite_updates() == []  # read and cleared
    agent.update(batch(obs_nan=True))
    assert agent.nonfinite_updates() == list(NONFINITE_KEYS)


# -- data-parallel ----------------------------------------------------------------------------------------------
class RecordingDist(Dist):
    def __init__(self):
        super().__init__(0, 1, 0, CPU, 60.0, None, None)
        self.broadcast, self.averaged, self.gathered = [], [], []

    def broadcast_agent(self, agent):
        self.broadcast.append(agent)
        super().broadcast_agent(agent)

    def average_gradients(self, params):
        params = list(params)
        self.averaged.append({id(p) for p in params})
        super().average_gradients(params)

    def gather(self, x):
        self.gathered.append(x.clone())
        return super().gather(x)


@pytest.fixture
def gloo():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    tdist.init_process_group("gloo", rank=0, world_size=1, init_method=f"tcp://127.0.0.1:{port}")
    try:
        yield
    finally:
        tdist.destroy_process_group()


def test_data_parallel_update_of_one_rank_equals_the_single_process_update(gloo):
    """A one-process group: the averaged gradients and the gathered Q values are this rank's own, so the update
    is exactly the single-process one (multitask, so the task ids must reach the policy's Q as well)."""
    task = torch.tensor([0, 1] * (B // 2))
    single, parallel = make(MT_SPEC, tau=0.3), make(MT_SPEC, tau=0.3)
    d = RecordingDist()
    parallel.enable_distributed(d)
    assert parallel._dist is d and d.broadcast == [parallel]
    for seed in (1, 2):
        out = []
        for agent in (single, parallel):
            torch.manual_seed(seed)
            out.append(agent.update(batch(seed, task=task)))
        for k in out[0]:
            torch.testing.assert_close(out[1][k], out[0][k], rtol=1e-6, atol=1e-7, msg=k)
    for (k, p), q in zip(single.model.state_dict().items(), parallel.model.state_dict().values(), strict=True):
        torch.testing.assert_close(q, p, rtol=1e-6, atol=1e-7, msg=k)
    assert parallel.scale.value.item() == pytest.approx(single.scale.value.item(), rel=1e-6) != 1.0
    world = {id(p) for g in parallel.optim.param_groups for p in g["params"]}
    pi = {id(p) for p in parallel.model.pi_net.parameters()}
    assert d.averaged == [world, pi, world, pi]
    assert len(d.gathered) == 2 and d.gathered[0].shape == (B, 1)


def test_distributed_policy_loss_gathers_q_at_t0(gloo):
    """_pi_loss_distributed = _pi_loss with the scale from the gathered Q at t=0 (one rank: its own)."""
    agent = make(MT_SPEC, tau=0.3)
    d = RecordingDist()
    agent.enable_distributed(d)
    zs, task = torch.randn(H + 1, B, agent.cfg.latent_dim), torch.tensor([1, 0] * (B // 2))
    agent.scale.value.fill_(1.5)
    torch.manual_seed(6)
    want = agent._pi_loss(zs, task, agent.scale.value)
    torch.manual_seed(6)
    q, _ = agent._pi_q(zs, task)
    torch.manual_seed(6)
    got = agent._pi_loss_distributed(zs, task)
    torch.testing.assert_close(d.gathered[0], q[0], rtol=0, atol=0)
    torch.testing.assert_close(got[0], want[0], rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(got[1], want[1], rtol=1e-6, atol=1e-7)
    assert got[1].item() != 1.5 and set(got[2]) == set(want[2])


# -- state ------------------------------------------------------------------------------------------------------
def test_state_round_trip_restores_weights_optimizers_and_scale():
    trained, fresh = make(seed=0), make(seed=5)
    for s in (1, 2):
        trained.update(batch(s))
    state = trained.state_dict()
    assert set(state) == {"model", "optim", "pi_optim", "scale"}
    fresh.load_state_dict(copy.deepcopy(state))
    assert fresh.scale.value.item() == trained.scale.value.item() != 1.0
    for name in ("optim", "pi_optim"):
        a, b = getattr(trained, name).state_dict(), getattr(fresh, name).state_dict()
        assert a["state"].keys() == b["state"].keys() and len(a["state"]) > 0
        for k in a["state"]:
            for key in ("exp_avg", "exp_avg_sq", "step"):
                torch.testing.assert_close(b["state"][k][key], a["state"][k][key], rtol=0, atol=0)
    for agent in (trained, fresh):
        torch.manual_seed(9)
        agent.update(batch(3))
    for (k, p), q in zip(trained.model.state_dict().items(), fresh.model.state_dict().values(), strict=True):
        torch.testing.assert_close(q, p, rtol=0, atol=0, msg=k)


def test_load_state_dict_is_strict_by_default_and_optional_parts_may_be_missing():
    src, dst = make(seed=0), make(seed=5)
    src.update(batch())
    model_only = {"model": copy.deepcopy(src.model.state_dict())}
    optim_before = copy.deepcopy(dst.optim.state_dict())
    dst.load_state_dict(model_only)  # no optimizer or scale states: the agent's own stay
    assert dst.optim.state_dict() == optim_before and dst.scale.value.item() == 1.0
    torch.testing.assert_close(dst.model.Qs.layers[0].weight, src.model.Qs.layers[0].weight, rtol=0, atol=0)
    partial = {"model": {k: v for k, v in src.model.state_dict().items() if not k.startswith("pi_net.")}}
    with pytest.raises(RuntimeError, match="pi_net"):
        dst.load_state_dict(partial)
    dst.load_state_dict(partial, strict=False)  # the caller may allow missing keys
    scale_only = {"model": src.model.state_dict(), "scale": src.scale.state_dict()}
    dst.load_state_dict(scale_only)
    assert dst.scale.value.item() == src.scale.value.item()


# -- warm_up ----------------------------------------------------------------------------------------------------
class Recorder:
    """Stand-ins for act and the compiled loss functions: they record their arguments (and whether the model was
    in training mode) and return tensors from which backward() works."""

    def __init__(self, agent):
        self.agent, self.calls = agent, []
        self.leaf = torch.zeros((), requires_grad=True)
        self.pi_leaf = torch.zeros((), requires_grad=True)
        self.zs = torch.randn(H + 1, B, agent.cfg.latent_dim, requires_grad=True)

    def act(self, obs, t0, eval_mode=False, task=None):
        self.calls.append(("act", obs, t0, eval_mode, task))
        return torch.zeros(obs.shape[0], A)

    def model_loss(self, obs, action, reward, terminated, task):
        self.calls.append(("model_loss", obs, action, reward, terminated, task, self.agent.model.training))
        return self.leaf * 2.0, self.zs * 1.0, {}

    def pi_loss(self, zs, task, scale):
        self.calls.append(("pi_loss", zs, task, scale))
        return self.pi_leaf * 3.0, scale, {}

    def pi_q(self, zs, task):
        self.calls.append(("pi_q", zs, task))
        return self.pi_leaf * torch.ones(H + 1, B, 1), {"tag": 1}

    def pi_objective(self, q, info, scale):
        self.calls.append(("pi_objective", q, info, scale))
        return q.mean() * 3.0, {}


def recorded(monkeypatch, agent):
    rec = Recorder(agent)
    for attr, fn in (("act", rec.act), ("_model_loss_fn", rec.model_loss), ("_pi_loss_fn", rec.pi_loss),
                     ("_pi_q_fn", rec.pi_q), ("_pi_objective", rec.pi_objective)):
        monkeypatch.setattr(agent, attr, fn)
    return rec


def test_warm_up_does_nothing_without_compile_or_off_the_cpu(compiled, monkeypatch):
    for agent in (make(loud=False), make(device=META, loud=False, compile="true")):
        rec = recorded(monkeypatch, agent)
        agent.warm_up(3)
        assert rec.calls == []


def _check_act_calls(calls, n, task):
    acts = [c for c in calls if c[0] == "act"]
    assert len(acts) == 3
    (_, obs, t0, ev, tk), *evals = acts
    assert obs.shape == (n, *task["obs_shape"]) and obs.dtype == task["dtype"] and not obs.any()
    assert t0.dtype == torch.bool and t0.shape == (n,) and t0.all() and ev is False
    assert (tk is None) if task["ids"] is None else (tk.dtype == torch.long and tk.tolist() == [0] * n)
    for (_, obs, t0, ev, tk), want_t0 in zip(evals, (True, False), strict=True):
        assert obs.shape == (1, *task["obs_shape"]) and obs.dtype == task["dtype"] and not obs.any()
        assert t0 is want_t0 and ev is True
        assert (tk is None) if task["ids"] is None else (tk.dtype == torch.long and tk.tolist() == [0])


def _check_model_loss_call(call, task):
    _, obs, action, reward, term, tk, training = call
    assert obs.shape == (H + 1, B, *task["obs_shape"]) and obs.dtype == task["dtype"] and not obs.any()
    for x, shape in ((action, (H, B, A)), (reward, (H, B, 1)), (term, (H, B, 1))):
        assert x.shape == shape and x.dtype == torch.float32 and not x.any()
    assert (tk is None) if task["ids"] is None else (tk.dtype == torch.long and tk.tolist() == [0] * B)
    assert training is True


@pytest.mark.parametrize("spec,dtype", [(SPEC, torch.float32), (MT_SPEC, torch.float32),
                                        (EnvSpec(task="t", domain="dmcontrol", obs_shape=(3, 4, 4), action_dim=A,
                                                 episode_length=500), torch.uint8)])
def test_warm_up_runs_every_graph_once_with_the_runs_shapes(compiled, monkeypatch, spec, dtype):
    agent = make(spec, loud=False, compile="true")
    rec = recorded(monkeypatch, agent)
    ids = "task" if spec.multitask else None
    info = {"obs_shape": spec.obs_shape, "dtype": dtype, "ids": ids}
    agent.warm_up(5)
    assert [c[0] for c in rec.calls] == ["act"] * 3 + ["model_loss", "pi_loss"]
    _check_act_calls(rec.calls, 5, info)
    _check_model_loss_call(rec.calls[3], info)
    _, zs, tk, scale = rec.calls[4]
    assert not zs.requires_grad and torch.equal(zs, rec.zs.detach()) and scale is agent.scale.value
    assert (tk is None) if ids is None else (tk.tolist() == [0] * B)
    assert rec.leaf.grad.item() == 2.0 and rec.pi_leaf.grad.item() == 3.0  # both backward passes ran
    assert not agent.model.training and all(p.grad is None for p in agent.model.parameters())


def test_warm_up_builds_its_dummy_batch_on_the_agents_device(compiled, monkeypatch):
    """Whatever torch's default device is (here meta), the dummy update batch is on the agent's device."""
    agent = make(MT_SPEC, loud=False, compile="true")
    rec = recorded(monkeypatch, agent)
    with META:
        agent.warm_up(1)
    _, obs, action, reward, term, tk, _ = rec.calls[3]
    assert all(x.device == CPU for x in (obs, action, reward, term, tk))


def test_world_model_loss_stays_on_the_batch_device():
    """The loss accumulators are created on the batch's device, not torch's default device (here meta)."""
    agent = make()
    b = batch()
    with META:
        loss, _, metrics = agent._model_loss(b.obs, b.action, b.reward, b.terminated, None)
    assert loss.device == CPU and all(v.device == CPU for v in metrics.values())
    assert math.isfinite(loss.item())


def test_warm_up_without_update_or_planning(compiled, monkeypatch):
    agent = make(loud=False, compile="true")
    rec = recorded(monkeypatch, agent)
    agent.warm_up(2, update=False)
    assert [c[0] for c in rec.calls] == ["act"] * 3
    agent = make(loud=False, compile="true", mpc="false")
    rec = recorded(monkeypatch, agent)
    agent.warm_up(2)
    assert [c[0] for c in rec.calls] == ["model_loss", "pi_loss"]


def test_warm_up_of_a_data_parallel_agent_compiles_the_q_graph(compiled, monkeypatch):
    agent = make(MT_SPEC, loud=False, compile="true")
    agent._dist = object()  # only its presence matters: warm_up runs no collectives
    rec = recorded(monkeypatch, agent)
    agent.warm_up(1)
    assert [c[0] for c in rec.calls] == ["act"] * 3 + ["model_loss", "pi_q", "pi_objective"]
    _, zs, tk = rec.calls[4]
    assert not zs.requires_grad and torch.equal(zs, rec.zs.detach()) and tk.tolist() == [0] * B
    _, q, info, scale = rec.calls[5]
    assert info == {"tag": 1} and q.shape == (H + 1, B, 1) and scale is agent.scale.value
    assert rec.pi_leaf.grad.item() == pytest.approx(3.0)


def test_warm_up_leaves_no_trace(compiled):
    """The real (eagerly run) graphs: afterwards weights, optimizer states, gradients, the running scale, the
    warm-start mean and the RNG state are as before."""
    agent = make(compile="true")
    agent.update(batch())
    agent.act(torch.randn(2, OBS), t0=True)
    state = copy.deepcopy(agent.state_dict())
    mean = agent.plan_mean
    mean_value = mean.clone()
    rng = torch.get_rng_state()
    calls = []
    for attr in ("_plan_fn", "_model_loss_fn", "_pi_loss_fn"):
        real = getattr(agent, attr)
        setattr(agent, attr, lambda *a, _real=real, _attr=attr, **k: calls.append(_attr) or _real(*a, **k))
    agent.warm_up(3)
    assert calls == ["_plan_fn"] * 3 + ["_model_loss_fn", "_pi_loss_fn"]
    assert torch.equal(torch.get_rng_state(), rng)
    assert agent.plan_mean is mean and torch.equal(mean, mean_value)
    after = agent.state_dict()
    for k, v in state["model"].items():
        torch.testing.assert_close(after["model"][k], v, rtol=0, atol=0, msg=k)
    assert after["scale"]["value"].item() == state["scale"]["value"].item()
    for name in ("optim", "pi_optim"):
        for k, s in state[name]["state"].items():
            for key, v in s.items():
                torch.testing.assert_close(after[name]["state"][k][key], v, rtol=0, atol=0)
    assert all(p.grad is None for p in agent.model.parameters()) and not agent.model.training


def test_plan_stats_average_the_training_plans_diagnostics_and_reset():
    """plan_std / plan_prior_share: the means over training planning calls and their envs of the planner's
    diagnostics; evaluation calls do not count; reading resets."""
    agent = make()
    stds = []
    plan = agent._plan_fn

    def recording(*args):
        out = plan(*args)
        if not args[6]:  # the noise-free flag: evaluation calls are not recorded
            stds.append(out[2])
        return out

    agent._plan_fn = recording
    obs = torch.randn(3, OBS)
    assert agent.plan_stats() == {}
    agent.act(obs, t0=True)
    agent.act(obs, t0=False)
    agent.act(obs[:1], t0=True, eval_mode=True)
    stats = agent.plan_stats()
    want = torch.stack(stds).mean(dim=(0, 1))
    assert len(stds) == 2 and stats["plan_std"] == pytest.approx(want[0].item(), rel=1e-5)
    assert stats["plan_prior_share"] == pytest.approx(want[1].item(), rel=1e-5, abs=1e-7)
    assert agent.cfg.min_std <= stats["plan_std"] <= agent.cfg.max_std and agent.plan_stats() == {}

"""Config parsing: reference key=value compatibility and clear errors."""

import pytest
import torch

from tdmpc2.config import MODEL_SIZES, Config, ConfigError, discount_for, parse_overrides, seed_steps_for


def test_defaults_are_the_papers():
    c = Config()
    assert (c.horizon, c.num_samples, c.num_elites, c.num_pi_trajs, c.iterations) == (3, 512, 64, 24, 6)
    assert (c.batch_size, c.lr, c.enc_lr_scale, c.grad_clip_norm, c.tau, c.rho) == (256, 3e-4, 0.3, 20, 0.01, 0.5)
    assert (c.consistency_coef, c.reward_coef, c.value_coef) == (20, 0.1, 0.1)
    assert (c.num_bins, c.vmin, c.vmax, c.num_q, c.dropout, c.simnorm_dim) == (101, -10, 10, 5, 0.01, 8)
    assert (c.min_std, c.max_std, c.temperature, c.entropy_coef) == (0.05, 2, 0.5, 1e-4)
    # the paper-era code's entropy term, which made the published curves (spec §2.3)
    assert c.entropy == "paper"
    # Q dropout in every Q evaluation (TD targets and planning too), as in the paper-era code (spec §2.1)
    assert c.q_dropout == "paper"


def test_reference_command_line():
    c = parse_overrides(["task=dog-run", "steps=7000000", "model_size=5", "seed=1"])
    assert (c.task, c.steps, c.model_size, c.seed) == ("dog-run", 7_000_000, 5, 1)
    assert parse_overrides(["steps=5*1000000"]).steps == 5_000_000
    assert parse_overrides(["steps=1e6"]).steps == 1_000_000
    assert parse_overrides(["compile=false", "mpc=False"]).mpc is False
    assert parse_overrides(["checkpoint=???"]).checkpoint is None


def test_model_size_presets_and_explicit_keys():
    for size, preset in MODEL_SIZES.items():
        c = parse_overrides([f"model_size={size}"])
        assert all(getattr(c, k) == v for k, v in preset.items())
    assert parse_overrides(["model_size=1", "mlp_dim=64"]).mlp_dim == 64
    assert parse_overrides(["task=mt30", "model_size=19"]).latent_dim == 512


@pytest.mark.parametrize(
    ("arg", "needle"),
    [
        ("horizn=3", "Did you mean: horizon"),
        ("rho=1.5", "rho=1.5 is out of range"),
        ("model_size=7", "choose one of: 1, 5, 19, 48, 317"),
        ("steps=abc", "expected an integer"),
        ("mpc=maybe", "expected a boolean"),
        ("num_elites=1000", "num_elites=1000 must be <= num_samples=512"),
        ("latent_dim=100", "divisible by simnorm_dim"),
        ("action_dim=3", "read from the environment"),
        ("device=tpu", "choose auto, cpu, cuda"),
        ("horizon", "expected key=value"),
    ],
)
def test_bad_input_is_explained(arg, needle):
    with pytest.raises(ConfigError, match=None) as e:
        parse_overrides([arg])
    assert needle in str(e.value)


def test_heuristics():
    c = Config()
    assert discount_for(c, 500) == pytest.approx(0.99)
    assert discount_for(c, 100) == pytest.approx(0.95)
    assert discount_for(c, 10_000) == pytest.approx(0.995)
    assert seed_steps_for(c, 500) == 2500 and seed_steps_for(c, 100) == 1000
    assert seed_steps_for(c.replace(seed_steps=7), 500) == 7


def test_derived_values():
    assert Config().bin_size == pytest.approx(0.2)
    assert Config(task="mt80").effective_task_dim == 96
    assert Config(task="mt30").effective_task_dim == 64
    assert Config(task="mt30", model_size=1).effective_task_dim == 96
    assert Config(task="walker-walk").effective_task_dim == 0


def test_fast_path_auto_resolves_per_device():
    from tdmpc2.agent import cpu_has_bf16, resolve_fast_path

    auto = parse_overrides(["compile=auto", "dtype=auto"])
    assert auto.compile is None and auto.dtype == "auto" and parse_overrides([]).compile is None
    cpu = resolve_fast_path(auto, torch.device("cpu"))
    assert cpu.compile is True and cpu.dtype == ("bfloat16" if cpu_has_bf16() else "float32")
    gpu = resolve_fast_path(auto, torch.device("cuda"))
    assert gpu.compile is False and gpu.dtype == "float32"
    # explicit settings win; float32 eager stays available everywhere
    eager = resolve_fast_path(parse_overrides(["compile=false"]), torch.device("cpu"))
    assert eager.compile is False and eager.dtype == "float32"
    assert resolve_fast_path(parse_overrides(["dtype=float32"]), torch.device("cpu")).dtype == "float32"


def test_mt30_19m_latent_size_applies_when_finetuning_from_mt30(tmp_path):
    """Spec §1.3: the 19M model has latent_dim 512 on mt30. A finetuning run names a single task, and its set is
    known from finetune_set= or, once read, from the checkpoint: both give the mt30 size."""
    from tdmpc2.finetune import resolve_finetune

    assert parse_overrides(["task=mt30", "model_size=19"]).latent_dim == 512
    assert parse_overrides(["task=mt80", "model_size=19"]).latent_dim == 768
    assert parse_overrides(["task=walker-run", "model_size=19", "finetune_set=mt30"]).latent_dim == 512
    assert parse_overrides(["task=walker-run", "model_size=19", "finetune_set=mt30", "latent_dim=256"]).latent_dim \
        == 256  # explicit keys win
    # an official mt30 file (30 task embeddings): the set, and with it the latent size, come from the checkpoint
    path = tmp_path / "mt30-19M.pt"
    torch.save({"model": {"_encoder.state.0.weight": torch.zeros(1024, 88), "_task_emb.weight": torch.zeros(30, 64)}},
               path)
    cfg, _ = resolve_finetune(parse_overrides(["task=walker-run", "model_size=19", f"finetune={path}"]))
    assert (cfg.finetune_set, cfg.latent_dim) == ("mt30", 512)
    cfg, _ = resolve_finetune(parse_overrides(["task=walker-run", "model_size=5", f"finetune={path}"]))
    assert cfg.latent_dim == 512  # the 5M preset's own size, untouched


def test_keep_run_settings_takes_only_run_defining_keys_not_given():
    """A resumed run's recorded learning settings win over this version's defaults, unless the command line gives
    them; what only steers the run (steps, evaluation, logging, fast paths) always comes from the command line.
    A run recorded before the entropy (q_dropout) key existed trained with the reference term (dropout)."""
    from tdmpc2.config import RUN_KEYS, given_keys, with_run_settings

    saved = {**parse_overrides(["task=cartpole-swingup", "model_size=1", "entropy=reference", "horizon=5",
                                "steps=100", "eval_freq=7", "compile=false"]).to_dict(), "unknown_old_key": 1}
    args = ["task=cartpole-swingup", "steps=300", "eval_freq=50", "resume=true"]
    cfg, kept = with_run_settings(parse_overrides(args), saved, given_keys(args))
    assert (cfg.entropy, cfg.horizon, cfg.model_size, cfg.latent_dim, cfg.num_q) == ("reference", 5, 1, 128, 2)
    assert (cfg.steps, cfg.eval_freq, cfg.compile) == (300, 50, None)
    assert set(kept) >= {"entropy=reference", "horizon=5", "model_size=1", "latent_dim=128"}
    # given on the command line: the command wins (model_size brings its preset's architecture keys)
    args = [*args, "entropy=squashed", "model_size=5"]
    cfg, kept = with_run_settings(parse_overrides(args), saved, given_keys(args))
    assert (cfg.entropy, cfg.model_size, cfg.latent_dim, cfg.horizon) == ("squashed", 5, 512, 5)
    assert kept == ["horizon=5"]
    # recorded before the key existed
    old = {k: v for k, v in saved.items() if k not in ("entropy", "q_dropout")}
    cfg = with_run_settings(parse_overrides(["resume=true"]), old, set())[0]
    assert (cfg.entropy, cfg.q_dropout) == ("reference", "reference")
    assert "steps" not in RUN_KEYS and "eval_freq" not in RUN_KEYS and "seed_steps" in RUN_KEYS
    assert "finetune_set" in RUN_KEYS  # a finetuning run's model has the set's task embedding
    assert set(RUN_KEYS) <= {f.name for f in __import__("dataclasses").fields(Config)}


def test_changed_keys_are_what_a_python_caller_set():
    """``train(cfg)`` without ``given`` (the Python API) treats the run-defining keys whose values differ from the
    defaults for the task and model size as given: a resumed run keeps its record for the others."""
    from tdmpc2.config import changed_keys, with_run_settings

    plain = parse_overrides(["task=cartpole-swingup"])
    assert changed_keys(plain) == {"task"}
    cfg = parse_overrides(["task=cartpole-swingup", "model_size=5", "horizon=5", "steps=9", "compile=false"])
    assert changed_keys(cfg) == {"task", "model_size", "horizon", "enc_dim", "mlp_dim", "latent_dim",
                                 "num_enc_layers", "num_q"}
    assert changed_keys(parse_overrides(["task=mt30"])) == {"task"}  # the task set's batch size is its default
    assert changed_keys(parse_overrides(["task=walker-run", "finetune_set=mt30", "model_size=19"])) \
        >= {"finetune_set", "model_size", "latent_dim"}
    saved = parse_overrides(["task=cartpole-swingup", "model_size=1", "entropy=reference"]).to_dict()
    kept, _ = with_run_settings(cfg, saved, changed_keys(cfg))
    assert (kept.entropy, kept.horizon, kept.model_size, kept.latent_dim) == ("reference", 5, 5, 512)
    kept, _ = with_run_settings(plain, saved, changed_keys(plain))
    assert (kept.entropy, kept.model_size, kept.latent_dim) == ("reference", 1, 128)


def test_keep_run_settings_edge_cases():
    """The mt30 exception to the 19M preset holds for a task set taken from the record; model_size=none sets no
    preset (the record's architecture is kept); a pixel run recorded before `render` existed keeps the fast
    rendering it had; a recorded value that no longer validates names the record and how to override it."""
    from tdmpc2.config import given_keys, with_run_settings

    saved = parse_overrides(["task=mt30", "model_size=19"]).to_dict()
    args = ["model_size=19", "work_dir=x", "resume=true"]
    cfg, _ = with_run_settings(parse_overrides(args), saved, given_keys(args))
    assert (cfg.task, cfg.latent_dim, cfg.batch_size) == ("mt30", 512, 1024)

    saved = parse_overrides(["task=cartpole-swingup", "model_size=1"]).to_dict()
    args = ["task=cartpole-swingup", "model_size=none", "resume=true"]
    assert "latent_dim" not in given_keys(args)
    cfg, _ = with_run_settings(parse_overrides(args), saved, given_keys(args))
    assert (cfg.mlp_dim, cfg.latent_dim, cfg.num_q) == (384, 128, 2)

    pixels = {k: v for k, v in parse_overrides(["task=cartpole-swingup", "obs=rgb"]).to_dict().items()
              if k != "render"}
    assert with_run_settings(parse_overrides(["resume=true"]), pixels, set())[0].render == "fast"
    state = {k: v for k, v in saved.items() if k != "render"}
    assert with_run_settings(parse_overrides(["resume=true"]), state, set())[0].render == "reference"

    bad = {**saved, "horizon": 0}
    with pytest.raises(ConfigError, match=r"run.s own recorded .*horizon=0.*override"):
        with_run_settings(parse_overrides(["resume=true"]), bad, set())


def test_from_saved_gives_keys_recorded_before_they_existed_their_former_value():
    """A checkpoint or config.json written before a key existed is read with the value runs then trained with, so
    that evaluating or exporting it plans as it did; a full record reads back as it was."""
    old = Config.from_saved({"task": "cartpole-swingup", "obs": "rgb", "latent_dim": 512, "gone_key": 3})
    assert (old.entropy, old.q_dropout, old.render, old.task) == ("reference", "reference", "fast", "cartpole-swingup")
    assert Config.from_saved({"task": "cartpole-swingup"}).render == "reference"
    full = parse_overrides(["task=cartpole-swingup", "model_size=1"])
    assert Config.from_saved(full.to_dict()) == full

"""Training pipeline: stages, exact resume, run-folder rules, NaN stop, logs, data-parallel equivalence."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import textwrap
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import exit_code, refused_in_one_line

from sva_jax import bench, runtime
from sva_jax import config as config_lib
from sva_jax.data import hdf5, loader
from sva_jax.logging import read_mcap, read_scalars
from sva_jax.models import families
from sva_jax.suite import get_suite
from sva_jax.train import checkpoint, policy, programs, trainer
from sva_jax.train.__main__ import main as train_main
from sva_jax.train.__main__ import parse

ACTIONLESS_TASK = "turn_on_the_stove"


def write_synthetic_suite(folder: str, hw: tuple[int, int] = (16, 16), demos: int = 3) -> None:
    """Simulator-free stand-ins for the tiny suite's files (same names and schema)."""
    os.makedirs(folder, exist_ok=True)
    for i, task in enumerate(get_suite("tiny")):
        episodes = [hdf5.synthetic_episode(30 + 2 * k, hw, seed=100 * i + k) for k in range(demos)]
        hdf5.write_episodes(os.path.join(folder, f"{task.name}_demo.hdf5"), episodes,
                            hdf5.DatasetAttrs(task.language, task.name),
                            masks={"train": list(range(demos - 1)), "valid": [demos - 1]})


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory) -> str:
    folder = str(tmp_path_factory.mktemp("data"))
    write_synthetic_suite(folder)
    return folder


def tiny_config(data_dir: str, run_dir: str, **overrides) -> config_lib.TrainConfig:
    cfg = config_lib.preset("tiny", run_dir=run_dir, log_every=1, checkpoint_every=3, sample_every=4)
    stage = config_lib.StageConfig(steps=2, batch_size=4, lr=1e-3, warmup_steps=1)
    cfg = dataclasses.replace(
        cfg,
        data=dataclasses.replace(cfg.data, data_dir=data_dir, actionless_tasks=(ACTIONLESS_TASK,)),
        vae_stage=stage, pretrain=stage, finetune=dataclasses.replace(stage, steps=6),
    )
    return dataclasses.replace(cfg, **overrides)


@pytest.fixture(scope="module")
def full_run(data_dir, tmp_path_factory) -> tuple[config_lib.TrainConfig, dict]:
    """One uninterrupted run of all three stages, shared by the tests below."""
    cfg = tiny_config(data_dir, str(tmp_path_factory.mktemp("runs") / "full"))
    return cfg, trainer.train(cfg, progress=False)


def _final(run_dir: str, stage: str = "finetune"):
    ckpt = checkpoint.StageCheckpoints(run_dir, stage)
    try:
        step = ckpt.latest_step()
        out = ckpt.manager.restore(step, args=checkpoint.ocp.args.Composite(
            state=checkpoint.ocp.args.StandardRestore(), ema=checkpoint.ocp.args.StandardRestore(),
            extra=checkpoint.ocp.args.JsonRestore()))
        return step, out["state"], out["ema"], out["extra"]
    finally:
        ckpt.close()


def test_all_stages_run_and_record(full_run):
    cfg, results = full_run
    assert [s for s in results] == ["vae", "pretrain", "finetune"]
    run_dir = cfg.run_dir
    for stage in ("vae", "pretrain", "finetune"):
        done = checkpoint.stage_done(run_dir, stage)
        assert done is not None and done["step"] == cfg.stage_config(stage).steps
    assert results["vae"]["latent_scale"] > 0
    for stage in ("vae", "pretrain", "finetune"):  # where each stage's time went, and the step loop's waits
        wall, waits = results[stage]["wall_s"], results[stage]["wait_s"]
        assert set(wall) == {"prepare", "restore", "compile", "steps", "finish"} and min(wall.values()) >= 0
        assert set(waits) == {"input", "dispatch", "device"} and sum(waits.values()) <= wall["steps"]
        parts = results[stage]["prepare_s"]  # the prepare phase by part, in order: they add up to it
        assert list(parts) == ["frozen", "build", "init", "latent_cache", "loader"]
        assert min(parts.values()) >= 0 and sum(parts.values()) <= wall["prepare"]
        assert 0 <= results[stage]["train"]["input_wait_frac"] <= 1
    finetune = results["finetune"]["metrics"]
    assert np.isfinite(finetune["valid_action_mse"]) and np.isfinite(finetune["valid_joint_action_mse"])
    assert "valid_action_mse" not in results["pretrain"]["metrics"]  # video only: no actions to score
    assert os.path.exists(os.path.join(run_dir, "action_stats.json"))
    step, state, ema, extra = _final(run_dir)
    assert step == 6 and int(state["step"]) == 6
    assert extra["loader"]["position"] > 0
    assert config_lib.from_json(extra["config"]) == cfg  # a checkpoint alone says what made it
    with open(policy.policy_json_path(run_dir)) as f:  # what loading the policy reads besides the weights
        doc = json.load(f)
    assert doc["latent_scale"] == results["vae"]["latent_scale"]
    assert doc["window"]["history"] == cfg.data.history and doc["window"]["image_hw"] == [16, 16]
    assert doc["action_stats"] == checkpoint.read_json(os.path.join(run_dir, "action_stats.json"))
    assert [os.path.basename(p) for p in doc["data"]["video"]] == [f"{ACTIONLESS_TASK}_demo.hdf5"]
    # EMA differs from the raw weights once training moved them.
    diffs = jax.tree.leaves(jax.tree.map(lambda a, b: float(np.abs(np.asarray(a) - np.asarray(b)).max()),
                                         state["params"], ema))
    assert max(diffs) > 0


def test_held_out_action_mse_scores_the_executed_actions_not_the_joint_ones():
    """valid_action_mse comes from the policy-mode predictor the evaluator executes; the actions sampled
    jointly with the video are reported apart (they were 6x worse on the gpu preset)."""
    rng = np.random.default_rng(0)
    targets = rng.uniform(-1, 1, (3, 4, 7)).astype(np.float32)
    batch = {"history": np.zeros((3, 2, 8, 8, 3), np.float32), "trace": np.zeros((3, 8, 8, 3), np.float32),
             "future": np.zeros((3, 2, 8, 8, 3), np.float32), "language_id": np.zeros(3, np.int32),
             "actions": targets, "has_actions": np.array([True, True, False]),
             "action_mask": np.array([[True] * 4, [True, True, False, False], [True] * 4])}
    program = programs.Program(stage="finetune", init=None, loss=None, model_inputs=None, sources=(),
                               windows_per_batch=3, tokens_per_sample=1, text=np.zeros((1, 4), np.float32))

    def act(ema, frozen, history, trace, lang, key):  # exact on the labelled steps
        return jnp.asarray(targets), None

    def video(ema, frozen, history, trace, lang, key):
        return jnp.zeros_like(targets), jnp.zeros((3, 2, 8, 8, 3))

    cfg = config_lib.preset("tiny")
    metrics, image = trainer.evaluate_policy(cfg, program, act, video, None, None, batch)
    labelled = batch["action_mask"] & batch["has_actions"][:, None]
    assert metrics["valid_action_mse"] == 0.0 and metrics["valid_windows"] == 3
    expected = float((np.square(targets).mean(-1) * labelled).sum() / labelled.sum())
    assert metrics["valid_joint_action_mse"] == pytest.approx(expected, rel=1e-6)
    assert image is not None and np.isfinite(metrics["valid_video_psnr"])
    metrics, image = trainer.evaluate_policy(cfg, program, act, None, None, None, batch)
    assert image is None and set(metrics) == {"valid_windows", "valid_action_mse"}


def test_mcap_log_has_losses_and_samples(full_run):
    cfg, _ = full_run
    path = os.path.join(cfg.run_dir, "train.mcap")
    scalars = read_scalars(path, "train/finetune")
    assert list(scalars["step"]) == [1, 2, 3, 4, 5, 6]
    assert np.isfinite(scalars["loss"]).all() and (scalars["samples_per_s"] > 0).all()
    assert {"video_loss", "action_loss", "grad_norm", "lr", "tokens_per_s"} <= set(scalars)
    topics = [topic for topic, _, _ in read_mcap(path)]
    assert {"samples/vae", "samples/finetune", "stage/finetune"} <= set(topics)
    assert topics.count("samples/finetune") == 2  # step 4 (sample_every) and the end of the stage
    assert topics.count("samples/vae") == 1  # 2 steps: only the end


def test_resume_equals_uninterrupted(full_run, tmp_path):
    """A chain of step-limited invocations ends bit-identical to the uninterrupted run: the first stops exactly
    at the end of pretrain, the second starts finetune and stops after 4 of its 6 steps, the third finishes."""
    cfg_full, _ = full_run
    run_dir = str(tmp_path / "resumed")
    os.makedirs(run_dir)
    for name in ("config.json", "action_stats.json", "data.json", "vae"):  # the VAE stage as the full run left it
        src = os.path.join(cfg_full.run_dir, name)
        (shutil.copytree if os.path.isdir(src) else shutil.copy)(src, os.path.join(run_dir, name))
    # With the closing probes warmed in a background thread (the GPU default; off on the CPU) and the loader's
    # workers processes (the gpu preset's) instead of threads: the same result.
    data = dataclasses.replace(cfg_full.data, worker_processes=True)
    cfg = dataclasses.replace(cfg_full, run_dir=run_dir, resume=True, max_steps_per_invocation=2, warm_probe="on",
                              data=data)
    first = trainer.train(cfg, progress=False)
    assert "stopped_early" in first and "pretrain" in first and "finetune" not in first
    assert checkpoint.stage_done(run_dir, "pretrain")["step"] == 2
    assert checkpoint.StageCheckpoints(run_dir, "finetune").latest_step() is None  # not one step over budget
    second = trainer.train(dataclasses.replace(cfg, max_steps_per_invocation=4), progress=False)
    assert "stopped_early" in second and "finetune" not in second
    assert checkpoint.stage_done(run_dir, "finetune") is None
    assert checkpoint.StageCheckpoints(run_dir, "finetune").latest_step() == 4
    third = trainer.train(dataclasses.replace(cfg, max_steps_per_invocation=0), progress=False)
    assert third["finetune"]["step"] == 6
    for stage in ("pretrain", "finetune"):
        _, state_a, ema_a, extra_a = _final(cfg_full.run_dir, stage)
        _, state_b, ema_b, extra_b = _final(run_dir, stage)
        for a, b in zip(jax.tree.leaves((state_a, ema_a)), jax.tree.leaves((state_b, ema_b))):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        assert extra_a["loader"] == extra_b["loader"]
        warm = checkpoint.stage_done(run_dir, stage)["warm_probe"]
        assert "error" not in warm and warm["seconds"] > 0, warm
        assert "warm_probe" not in checkpoint.stage_done(cfg_full.run_dir, stage)  # auto: not on a CPU


def test_warm_probe_only_on_one_device_of_an_accelerator_or_when_asked():
    one, two = types.SimpleNamespace(devices=np.zeros(1)), types.SimpleNamespace(devices=np.zeros(2))
    cfg = config_lib.preset("tiny")
    assert jax.default_backend() == "cpu" and not trainer.warms_probe(cfg, one)  # auto: an accelerator's
    assert trainer.warms_probe(dataclasses.replace(cfg, warm_probe="on"), one)
    assert not trainer.warms_probe(dataclasses.replace(cfg, warm_probe="on"), two)  # collectives from two threads
    assert not trainer.warms_probe(dataclasses.replace(cfg, warm_probe="off"), one)


_PRECOMPILE_SCRIPT = """
import json, sys
from sva_jax import runtime
runtime.configure()
import jax
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)  # the tiny steps compile in under a second
from sva_jax import config as config_lib
from sva_jax.train import trainer
with open(sys.argv[1]) as f:
    cfg = config_lib.from_json(json.load(f))
trainer.train(cfg, progress=False)
"""


def test_the_finetune_step_is_compiled_during_pretraining_and_loaded_from_the_cache(full_run, tmp_path):
    """warm_probe on (an accelerator's default) with the persistent cache on: the finetune step is compiled
    in the background during pretraining, and finetune's own compile is a cache load of that program, not a
    second entry; done.json says so. The VAE stage is the shared run's."""
    cfg_full, _ = full_run
    cfg = dataclasses.replace(cfg_full, run_dir=str(tmp_path / "run"), resume=True, warm_probe="on")
    os.makedirs(cfg.run_dir)
    for name in ("config.json", "action_stats.json", "data.json", "vae"):
        src = os.path.join(cfg_full.run_dir, name)
        (shutil.copytree if os.path.isdir(src) else shutil.copy)(src, os.path.join(cfg.run_dir, name))
    path = tmp_path / "config.json"
    path.write_text(json.dumps(config_lib.to_json(cfg)))
    cache = tmp_path / "cache"
    env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COMPILATION_CACHE_DIR=str(cache), JAX_LOG_COMPILES="1")
    env.pop("SVA_JAX_CACHE", None)
    proc = subprocess.run([sys.executable, "-c", _PRECOMPILE_SCRIPT, str(path)], env=env, capture_output=True,
                          text=True, timeout=900, cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert proc.returncode == 0, proc.stderr[-4000:]
    done = checkpoint.stage_done(cfg.run_dir, "finetune")
    assert done["precompiled"]["while"] == "pretrain" and "error" not in done["precompiled"], done["precompiled"]
    assert "precompiled" not in checkpoint.stage_done(cfg.run_dir, "pretrain")  # the VAE's latent scale is in it
    steps = sorted(p.name for p in cache.iterdir() if p.name.startswith("jit_step-"))
    assert len(steps) == 2, steps  # pretrain, finetune: finetune's compile found the precompiled one
    assert "Persistent compilation cache hit for 'jit_step'" in proc.stderr
    # said as each stage's step is ready, so a run cut short before its done.json still tells
    ready = [line for line in proc.stderr.splitlines() if ": step ready in " in line]
    assert [line.split(":")[0] for line in ready] == ["pretrain", "finetune"], ready
    assert "compiled ahead in" in ready[1] and "while pretrain ran" in ready[1] and "ahead" not in ready[0]


def test_run_folder_rules(full_run):
    cfg, _ = full_run
    with pytest.raises(checkpoint.RunFolderError, match="--resume"):
        checkpoint.prepare_run_dir(cfg)
    changed = dataclasses.replace(cfg, resume=True, finetune=dataclasses.replace(cfg.finetune, lr=5e-4))
    with pytest.raises(checkpoint.RunFolderError, match="finetune.lr"):
        checkpoint.prepare_run_dir(changed)
    # Same config with --resume (the default trace mode spelled out is the same run): nothing retrains.
    again = trainer.train(dataclasses.replace(cfg, resume=True, trace_mode="channel"), progress=False)
    assert again["finetune"]["step"] == 6
    with pytest.raises(checkpoint.RunFolderError, match="no run to resume"):
        checkpoint.prepare_run_dir(dataclasses.replace(cfg, run_dir=cfg.run_dir + "-absent", resume=True))


def test_cli_refuses_occupied_folder_with_exit_2(full_run, capsys):
    cfg, _ = full_run
    code = exit_code(train_main, ["--preset", "tiny", "--run-dir", cfg.run_dir, "--data.data-dir", cfg.data.data_dir])
    assert code == 2
    assert "already holds a run" in capsys.readouterr().err


def test_refused_input_leaves_no_run_folder(data_dir, tmp_path, capsys):
    """An unusable --data.extra-video file is named in one error line, and the run folder is never made."""
    bad = tmp_path / "hand_demo.hdf5"
    bad.write_bytes(b"not hdf5")
    run_dir = tmp_path / "run"
    argv = ["--preset", "tiny", "--run-dir", str(run_dir), "--data.data-dir", data_dir, "--data.extra-video", str(bad)]
    assert str(bad) in refused_in_one_line(train_main, argv, capsys)
    assert not run_dir.exists()


def test_cli_parses_presets_and_aliases(capsys):
    cfg = parse(["--trace-span", "fixed", "--model", "uva", "--preset", "gpu", "--optim.grad-clip", "0.5"])
    assert cfg.preset == "gpu" and cfg.bf16 and cfg.data.image_size == 128
    assert cfg.sva.transformer.attention == "xla" and parse(["--preset", "gpu", "--no-bf16"]).bf16 is False
    cudnn = parse(["--preset", "gpu", "--sva.transformer.attention", "cudnn"])
    assert cudnn.model_config().transformer.attention == "cudnn"
    with pytest.raises(SystemExit):  # float32 and cuDNN's attention: one error line naming the fix
        parse(["--preset", "gpu", "--no-bf16", "--sva.transformer.attention", "cudnn"])
    assert "--sva.transformer.attention xla" in capsys.readouterr().err
    assert cfg.data.trace_span == "fixed" and cfg.optim.grad_clip == 0.5
    assert cfg.resolved_run_dir() == "runs/gpu-uva-fixed"
    mcfg = cfg.model_config()
    assert mcfg.trace_mode == "none" and mcfg.use_lang and mcfg.compute_dtype == "bfloat16"
    assert parse([]).preset == "demo" and parse(["--preset=tiny"]).data.image_size == 16
    # the gpu preset's SVA takes the task's words besides the trace; --sva.no-use-lang: the trace alone
    gpu_sva = parse(["--preset", "gpu"]).model_config()
    assert (gpu_sva.trace_mode, gpu_sva.use_lang) == ("channel", True)
    assert parse(["--preset", "gpu", "--sva.no-use-lang"]).model_config().use_lang is False
    assert parse([]).model_config().use_lang is False
    sva = parse(["--preset", "tiny", "--trace-mode", "sequence", "--data.history", "3", "--data.future", "3"])
    assert sva.resolved_run_dir() == "runs/tiny-sva-sequence"
    assert (sva.model_config().trace_mode, sva.model_config().n_history) == ("sequence", 3)
    assert parse(["--model", "dp_tr", "--data.chunk", "8"]).model_config().horizon == 8
    for name in config_lib.PRESETS:
        config_lib.preset(name).check()


def test_trace_thickness_flag_reaches_the_windows_the_policy_sees():
    """--data.trace-thickness draws the trace images of training windows at that width, and the window
    spec the evaluator and the steering page render with (policy.json's "window") carries it."""
    from sva_jax.data import traces, windows

    thick = programs.window_spec(parse(["--preset", "tiny", "--data.trace-thickness", "4"]))
    default = programs.window_spec(parse(["--preset", "tiny"]))
    assert thick.trace_thickness == 4 and default.trace_thickness is None
    points = np.array([[2.0, 8.0], [14.0, 8.0]])
    wide, narrow = (traces.render_uint8(points, 16, 16, s.trace_thickness) for s in (thick, default))
    assert (wide.max(-1) > 0).sum() > (narrow.max(-1) > 0).sum()
    assert config_lib.from_json(config_lib.to_json(thick), windows.WindowSpec) == thick
    with pytest.raises(ValueError, match="trace_thickness"):
        dataclasses.replace(thick, trace_thickness=0)


def test_action_pad_flag_reaches_the_windows():
    """--data.action-pad picks what a chunk holds past its demo's end ("repeat", the last action, by
    default); policy.json's window carries it, and one written before the field existed reads as the default."""
    from sva_jax.data import windows

    assert programs.window_spec(parse(["--preset", "tiny"])).action_pad == "repeat"
    hold = programs.window_spec(parse(["--preset", "tiny", "--data.action-pad", "hold"]))
    assert hold.action_pad == "hold"
    assert config_lib.from_json(config_lib.to_json(hold), windows.WindowSpec) == hold
    old = {k: v for k, v in config_lib.to_json(hold).items() if k != "action_pad"}
    assert config_lib.from_json(old, windows.WindowSpec).action_pad == "repeat"


def test_vae_stage_trains_on_trace_images_when_asked(data_dir, tmp_path):
    """--vae.trace-fraction puts that share of each vae-stage batch's images as the windows' trace images
    (loading enough windows for both); 0 keeps frames only."""
    cfg = parse(["--preset", "tiny", "--run-dir", str(tmp_path / "r"), "--data.data-dir", data_dir,
                 "--vae-stage.batch-size", "8", "--vae.trace-fraction", "0.25"])
    files = programs.data_files(cfg)
    mixed, plain = (programs.build(c, "vae", files, ()) for c in
                    (cfg, dataclasses.replace(cfg, vae=dataclasses.replace(cfg.vae, trace_fraction=0.0))))
    assert cfg.data.history + cfg.data.future == 4  # frames a window: 6 frames + 2 traces take 2 windows
    assert (mixed.windows_per_batch, plain.windows_per_batch) == (2, 2)
    n, hw = mixed.windows_per_batch, (16, 16, 3)
    batch = {"history": np.full((n, cfg.data.history) + hw, 0.1, np.float32),
             "future": np.full((n, cfg.data.future) + hw, 0.2, np.float32),
             "trace": np.stack([np.full(hw, -0.5 - 0.1 * i, np.float32) for i in range(n)])}
    images = mixed.model_inputs(batch)["frames"]
    assert images.shape == (8,) + hw
    np.testing.assert_array_equal(images[6:], batch["trace"])  # 2 of 8: the two windows' traces, last
    assert set(np.unique(images[:6])) == {np.float32(0.1), np.float32(0.2)}
    frames_only = plain.model_inputs(batch)["frames"]
    assert frames_only.shape == (8,) + hw and (frames_only > 0).all()
    high = dataclasses.replace(cfg, vae=dataclasses.replace(cfg.vae, trace_fraction=0.75))
    assert programs.build(high, "vae", files, ()).windows_per_batch == 6  # 6 traces need 6 windows


def test_vae_stage_reports_trace_reconstruction(full_run):
    """The vae stage scores its reconstruction of held-out trace images next to frames: SVA encodes them."""
    _, results = full_run
    metrics = results["vae"]["metrics"]
    assert metrics["valid_traces"] == 16 and np.isfinite(metrics["valid_trace_psnr"])
    assert metrics["valid_trace_psnr"] != metrics["valid_psnr"]
    assert 0.0 < metrics["valid_trace_line_error"] <= 1.0


def test_vae_traces_experiment_scores_lines_and_ends(full_run, tmp_path, capsys):
    """experiments.vae_traces: a perfect reconstruction scores IoU 1 and its end 0 px off, a black one IoU 0
    and no end; on a trained run it reports the vae stage's own numbers; a run without one exits 2."""
    from experiments import vae_traces
    from sva_jax.data import traces

    line = traces.render(np.array([[2.0, 2.0], [13.0, 12.0]]), 16, 16)[None]
    assert vae_traces.line_scores(line, line) == {"line_iou": 1.0, "end_px_median": 0.0, "ends_found": 1}
    black = vae_traces.line_scores(line, np.zeros_like(line))
    assert black["line_iou"] == 0.0 and black["ends_found"] == 0 and black["end_px_median"] is None
    cfg, _ = full_run
    out = tmp_path / "vae_traces.json"
    vae_traces.main([cfg.run_dir, "--windows", "4", "--out", str(out), "--png-dir", str(tmp_path)])
    (row,) = json.loads(out.read_text())
    assert row["vae_steps"] == cfg.vae_stage.steps and row["valid_traces"] == 4 and 0.0 <= row["line_iou"] <= 1.0
    assert (tmp_path / f"{os.path.basename(cfg.run_dir)}_vae_traces.png").exists()
    assert "nothing" in refused_in_one_line(vae_traces.main, [str(tmp_path / "nothing")], capsys)


@pytest.mark.parametrize("argv", [
    ["--sva.n-history", "3"], ["--sva.trace-mode", "none"], ["--sva.compute-dtype", "bfloat16"],
    ["--dp.cond-mode", "trace"], ["--dp.horizon", "8"],  # filled in from data / model / bf16: not flags
    ["--model", "uva", "--trace-mode", "channel"], ["--model", "dp", "--trace-mode", "sequence"],
    ["--model", "gpt"], ["--preset", "huge"], ["--vae.trace-fraction", "1"],
])
def test_cli_refuses_derived_and_conflicting_flags(argv, capsys):
    line = refused_in_one_line(parse, argv, capsys)
    if "--trace-mode" in argv:
        assert "TrainConfig.trace_mode" in line


def test_format_1_configs_upgrade():
    """Run folders written before trace_mode was left unset by default still load (and resume)."""
    for model, saved, loaded in (("sva", "channel", "channel"), ("sva", "sequence", "sequence"),
                                 ("uva", "none", "none"), ("dp", "channel", None)):
        data = {**config_lib.to_json(config_lib.preset("tiny", model=model)), "trace_mode": saved}
        cfg = config_lib.from_json(config_lib.upgrade(data, "sva_jax.train_config/1"))
        assert cfg.trace_mode == loaded
        default = config_lib.preset("tiny", model=model)  # what the same flags make now
        assert config_lib.diff(config_lib.canonical(cfg), config_lib.canonical(default)) == (
            ["trace_mode"] if saved == "sequence" else [])


def test_config_json_round_trip():
    cfg = parse(["--preset", "tiny", "--data.actionless-tasks", "a", "b", "--model", "dp_tr"])
    back = config_lib.from_json(config_lib.to_json(cfg))
    assert back == cfg and config_lib.diff(cfg, back) == []
    with pytest.raises(ValueError, match="unknown field"):
        config_lib.from_json({**config_lib.to_json(cfg), "bogus": 1}, source="x.json")


def test_paper_preset_uses_libero10_actions_and_libero90_video():
    cfg = config_lib.preset("paper")
    files = programs.data_files(cfg)
    base = lambda paths: {os.path.basename(p).removesuffix("_demo.hdf5") for p in paths}  # noqa: E731
    assert base(files.robot) == {t.name for t in get_suite("libero10")}
    assert base(files.video) == {t.name for t in get_suite("libero90")}
    everything = dataclasses.replace(cfg.data, actionless_tasks=("libero10", "libero90"))
    with pytest.raises(ValueError, match="finetune stage needs tasks with actions"):
        programs.data_files(dataclasses.replace(cfg, data=everything))
    unseen = dataclasses.replace(cfg.data, actionless_tasks=(), exclude_tasks=("libero90",))
    files = programs.data_files(dataclasses.replace(cfg, data=unseen))
    assert base(files.robot) == {t.name for t in get_suite("libero10")} and files.video == ()
    with pytest.raises(ValueError, match="not in suite 'tiny'"):
        programs.data_files(dataclasses.replace(cfg, data=dataclasses.replace(everything, suite="tiny")))


def test_dataset_is_regenerated_when_an_excluded_tasks_file_is_missing(data_dir, tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(trainer.generate_lib, "generate", lambda gcfg, todo: calls.append((gcfg, todo)))
    excluded = get_suite("tiny")[0].name
    cfg = tiny_config(data_dir, str(tmp_path / "r"))
    cfg = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, exclude_tasks=(excluded,)))
    trainer.ensure_dataset(cfg)
    assert calls == []  # every file there
    partial = str(tmp_path / "partial")
    shutil.copytree(data_dir, partial)
    os.remove(programs.task_file(dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, data_dir=partial)),
                                 excluded))
    trainer.ensure_dataset(dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, data_dir=partial)))
    assert [c.out for c, _ in calls] == [partial]  # evaluation needs the excluded task's held-out demos
    assert calls[0][1] == {excluded: None}  # what is missing, surveyed once and handed to the generator


def test_nan_loss_stops_with_last_good_checkpoint(data_dir, tmp_path, monkeypatch):
    cfg = tiny_config(data_dir, str(tmp_path / "nan"), stage="vae",
                      vae_stage=config_lib.StageConfig(steps=8, batch_size=4, lr=1e-3, warmup_steps=1))
    real_build = programs.build

    def poisoned_build(*args, **kwargs):
        program = real_build(*args, **kwargs)
        calls = {"n": 0}

        def inputs(batch):
            out = program.model_inputs(batch)
            calls["n"] += 1
            out["frames"] = loader.images_to_float(out["frames"])  # the loader's uint8 cannot hold a NaN
            if calls["n"] > 4:  # batch of step 5 onwards
                out["frames"] = np.full_like(out["frames"], np.nan)
            return out

        return dataclasses.replace(program, model_inputs=inputs)

    monkeypatch.setattr(programs, "build", poisoned_build)
    with pytest.raises(trainer.NonFiniteLoss, match="last good checkpoint: step 3"):
        trainer.train(cfg, progress=False)
    assert checkpoint.stage_done(cfg.run_dir, "vae") is None
    step, state, ema, _ = _final(cfg.run_dir, "vae")
    assert step == 3 and int(state["step"]) == 3
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves((state, ema)))


def test_bundle_acts_in_environment_units(full_run, tmp_path):
    cfg, _ = full_run
    bundle = policy.load_bundle(cfg.run_dir)
    # A run folder from before policy.json (latent scale under the vae done.json's "meta") loads the same policy.
    legacy = str(tmp_path / "legacy")
    shutil.copytree(cfg.run_dir, legacy, ignore=shutil.ignore_patterns("eval"))
    os.remove(policy.policy_json_path(legacy))
    done = checkpoint.stage_done(legacy, "vae")
    done["meta"] = {"latent_scale": done.pop("latent_scale")}
    checkpoint.write_json(checkpoint.stage_done_path(legacy, "vae"), done)
    old = policy.load_bundle(legacy)
    assert (old.name, old.step, old.window, old.data_dir, old.uses_trace) == (
        bundle.name, bundle.step, bundle.window, bundle.data_dir, bundle.uses_trace)
    assert old.action_stats.to_json() == bundle.action_stats.to_json()
    assert old.encode_frames.args[0].latent_scale == bundle.encode_frames.args[0].latent_scale > 0
    assert bundle.model == "sva" and bundle.name == "sva-channel" and bundle.uses_trace and bundle.step == 6
    h, w = bundle.image_hw
    b, hist = 2, bundle.window.history
    rng = np.random.default_rng(0)
    history = rng.uniform(-1, 1, (b, hist, h, w, 3)).astype(np.float32)
    trace = rng.uniform(-1, 1, (b, h, w, 3)).astype(np.float32)
    lang = bundle.embed_language(["put the cube in the basket"] * b)
    actions = runtime.jit_model(bundle.act)(history, np.ones((b, hist), bool), trace, lang, jax.random.PRNGKey(0))
    assert actions.shape == (b, bundle.window.chunk, 7) and np.isfinite(np.asarray(actions)).all()
    lo, hi = bundle.action_stats.minimum, bundle.action_stats.maximum  # clip_sample keeps [-1, 1] -> [min, max]
    assert (np.asarray(actions) >= lo - 1e-4).all() and (np.asarray(actions) <= hi + 1e-4).all()
    future, _ = runtime.jit_model(bundle.predict_video)(history, np.ones((b, hist), bool), trace, lang,
                                                        jax.random.PRNGKey(1))
    assert future.shape == (b, bundle.window.future, h, w, 3)
    with pytest.raises(checkpoint.RunFolderError, match="does not exist"):
        policy.load_bundle(cfg.run_dir + "-missing")


def test_trained_sva_runs_through_the_eval_harness(full_run, tmp_path):
    """A few-step SVA, loaded from its run folder, steers rollouts of the MJX batch end to end."""
    from sva_jax.eval.cli import run as run_eval
    from sva_jax.eval.config import EvalConfig

    cfg, _ = full_run
    tasks = ("put_the_cube_in_the_basket", "open_the_drawer_of_the_cabinet")
    ecfg = EvalConfig(traces="human", run_dir=cfg.run_dir, tasks=tasks, traces_per_task=1, max_steps=16,
                      execute_steps=4, out=str(tmp_path / "eval"), progress=False, shadows=False,
                      videos_per_task=1, video_size=32)
    results, out = run_eval(ecfg)
    metrics = results.metrics
    assert sorted(metrics["per_task"]) == sorted(tasks) and metrics["episodes"] == 2
    for name in ("metrics.json", "report.md", "eval.mcap"):
        assert os.path.exists(os.path.join(out, name)), name
    with open(os.path.join(out, "metrics.json")) as f:
        saved = json.load(f)
    assert saved["header"]["model"] == "sva" and saved["header"]["checkpoint_step"] == 6
    assert all(np.isfinite(e["trace_error"]) for e in saved["episodes"])


def _mean_action_family() -> families.Family:
    """The least a model family provides: parameters, inputs, loss and act (here: one learned action chunk)."""

    def loss(s, params, frozen, batch, key):
        err = jnp.mean(jnp.square(batch["actions"] - params["chunk"]))
        return err, {"loss": err}

    def act(s, params, frozen, history, trace, lang, key):
        return jnp.broadcast_to(params["chunk"], (history.shape[0],) + params["chunk"].shape)

    return families.Family(
        name="mean_action", model_config=lambda cfg: cfg.data.chunk, run_name=lambda cfg: "mean_action",
        uses_trace=lambda s: False, init=lambda s, key: {"chunk": jnp.full((s.model, 7), 0.5, jnp.float32)},
        inputs=lambda s, batch, text: {"actions": batch["actions"]}, loss=loss, act=act)


def test_a_registered_family_trains_through_the_cli_and_loads(data_dir, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(families, "FAMILIES", dict(families.FAMILIES))
    families.register(_mean_action_family())
    cfg = parse(["--preset", "tiny", "--model", "mean_action"])
    assert cfg.stages == ("finetune",) and cfg.resolved_run_dir() == "runs/tiny-mean_action"
    run_dir = str(tmp_path / "mean")
    code = exit_code(train_main, ["--preset", "tiny", "--model", "mean_action", "--run-dir", run_dir,
                                  "--data.data-dir", data_dir, "--finetune.steps", "1", "--finetune.warmup-steps", "0"])
    assert code == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out)
    assert list(summary["stages"]) == ["finetune"] and np.isfinite(summary["stages"]["finetune"]["valid_action_mse"])
    with open(policy.policy_json_path(run_dir)) as f:
        assert json.load(f)["latent_scale"] is None
    bundle = policy.load_bundle(run_dir)
    assert (bundle.name, bundle.model, bundle.step, bundle.uses_trace) == ("mean_action", "mean_action", 1, False)
    assert bundle.predict_video is None and bundle.encode_frames is None and bundle.data_dir == data_dir
    h, w = bundle.image_hw
    history = np.zeros((2, bundle.window.history, h, w, 3), np.float32)
    actions = np.asarray(bundle.act(history, np.ones((2, bundle.window.history), bool), history[:, 0],
                                    bundle.embed_language(["a", "b"]), jax.random.PRNGKey(0)))
    assert actions.shape == (2, cfg.data.chunk, 7)
    moved = bundle.action_stats.normalize(actions) - 0.5  # one step of training moved the chunk off its init
    assert np.abs(moved).max() > 0 and np.abs(moved).max() < 0.1


def test_a_policy_trained_with_proprio_reads_the_simulators_state_in_the_evaluator(data_dir, tmp_path, capsys):
    """--data.proprio: DP trains on the files' obs keys (normalized, statistics in policy.json); the loaded
    bundle takes them in environment units, refuses to act without them, and the evaluator's plan passes the
    env state's keys in the window's order."""
    from sva_jax.eval.policy import PlanInput, from_bundle

    run_dir = str(tmp_path / "dp")
    code = exit_code(train_main, ["--preset", "tiny", "--model", "dp", "--run-dir", run_dir, "--data.data-dir",
                                  data_dir, "--data.proprio", "gripper_states", "ee_pos", "--finetune.steps", "2"])
    assert code == 0, capsys.readouterr().err
    summary = json.loads(capsys.readouterr().out)
    assert np.isfinite(summary["stages"]["finetune"]["valid_action_mse"])
    with open(policy.policy_json_path(run_dir)) as f:
        saved = json.load(f)
    assert saved["window"]["proprio"] == ["gripper_states", "ee_pos"] and len(saved["proprio_stats"]["min"]) == 5
    bundle = policy.load_bundle(run_dir)
    assert bundle.window.proprio == ("gripper_states", "ee_pos")
    h, w = bundle.image_hw
    b, hist = 2, bundle.window.history
    rng = np.random.default_rng(0)
    history = rng.uniform(-1, 1, (b, hist, h, w, 3)).astype(np.float32)
    mask, lang = np.ones((b, hist), bool), bundle.embed_language(["a task"] * b)
    obs = {"ee_pos": np.array([[0.1, 0.0, 1.0], [-0.1, 0.1, 0.9]], np.float32),
           "gripper_states": np.array([[0.04, -0.04], [0.0, 0.0]], np.float32), "ee_ori": np.zeros((b, 3))}
    proprio = np.concatenate([obs["gripper_states"], obs["ee_pos"]], axis=1)
    act = runtime.jit_model(bundle.act)
    key = jax.random.PRNGKey(0)
    actions = np.asarray(act(history, mask, history[:, 0], lang, key, proprio=proprio))
    assert actions.shape == (b, bundle.window.chunk, 7)
    assert np.abs(actions - np.asarray(act(history, mask, history[:, 0], lang, key, proprio=proprio[::-1]))).max() > 0
    with pytest.raises(ValueError, match=r"reads its proprio \['gripper_states', 'ee_pos'\]; none was given"):
        bundle.act(history, mask, history[:, 0], lang, key)
    seen = {}  # the evaluator's plan, given the env state: what it hands the bundle
    recording = dataclasses.replace(bundle, act=lambda *args, **kwargs: seen.update(kwargs) or actions)
    state = types.SimpleNamespace(obs=obs)  # what the harness's plan reads: the env state's observation
    from_bundle(recording).plan(None, (), PlanInput(state, history, mask, history[:, 0], lang), key)
    np.testing.assert_array_equal(np.asarray(seen["proprio"]), proprio)  # the window's keys, in its order


DATA_PARALLEL_SCRIPT = textwrap.dedent(
    """
    import dataclasses, json, sys
    import jax, jax.numpy as jnp, numpy as np
    sys.path.insert(0, {tests!r})
    from test_train import tiny_config
    from sva_jax import runtime
    from sva_jax.models import vae
    from sva_jax.train import optim, programs, sharding, trainer

    assert len(jax.devices()) == 4, jax.devices()
    out = {{}}
    for model in ("sva",):
        # Images through the loader (no latent cache: it needs a trained VAE stage); sharding is the same.
        cfg = tiny_config({data!r}, "unused", model=model, latent_cache=False)
        files = programs.data_files(cfg)
        stats, languages = trainer.dataset_facts(cfg, files, trainer.open_datasets(files), {tmp!r})
        program = programs.build(cfg, "finetune", files, languages, latent_scale=1.0)
        frozen = {{"vae": vae.init(jax.random.PRNGKey(1), cfg.vae)}}
        with trainer.stage_loader(cfg, program, stats, 4, 0, prefetch=0) as loader:  # uint8 images, as trained
            batch = program.model_inputs(loader.batch_at({{"epoch": 0, "position": 0}}))
            assert batch["history"].dtype == np.uint8
        sc = cfg.finetune
        tx, lr = optim.optimizer(sc, cfg.optim), optim.schedule(sc, cfg.optim)
        step = trainer.make_train_step(program.loss, tx, lr, cfg.optim, jax.random.PRNGKey(3))
        params = program.init(jax.random.PRNGKey(0))
        results = {{}}
        for name, devices, fsdp in (("one", jax.devices()[:1], False), ("dp4", jax.devices(), False),
                                    ("fsdp4", jax.devices(), True)):
            sharding.FSDP_MIN_SIZE = 0  # tiny weights: shard everything that divides
            mesh = sharding.make_mesh(devices)
            state = trainer.init_state(params, tx)
            sh = sharding.state_sharding(state, mesh, fsdp)
            fsh = sharding.state_sharding(frozen, mesh, False)
            fn = runtime.jit_model(step, in_shardings=(sh, fsh, sharding.batch_sharding(mesh)),
                                   out_shardings=(sh, sharding.replicated(mesh)))  # as the trainer compiles it
            st, m = fn(jax.device_put(state, sh), jax.device_put(frozen, fsh), sharding.global_batch(batch, mesh))
            st, m = fn(st, jax.device_put(frozen, fsh), sharding.global_batch(batch, mesh))
            if fsdp:
                specs = {{str(x.sharding.spec) for x in jax.tree.leaves(st["params"])}}
                assert any("data" in s for s in specs), specs
            results[name] = (jax.device_get(st["params"]), float(m["loss"]), float(m["grad_norm"]))
        ref = jax.tree.leaves(results["one"][0])
        out[model] = {{}}
        for name in ("dp4", "fsdp4"):
            err = max(float(np.abs(a - b).max()) for a, b in zip(ref, jax.tree.leaves(results[name][0])))
            out[model][name] = {{"max_param_diff": err, "loss": results[name][1], "loss_one": results["one"][1],
                                 "grad_norm": results[name][2], "grad_norm_one": results["one"][2],
                                 "lr": float(sc.lr)}}
    print("RESULT " + json.dumps(out))
    """
)


def test_model_programs_compiler_options(monkeypatch):
    """The process keeps XLA:CPU's fusion emitters off for MJX (conftest, runtime.configure); a network's
    program turns them back on, without which a sum over an array with a unit axis took 11 s to compile."""
    import time

    assert "--xla_cpu_use_fusion_emitters=false" in os.environ["XLA_FLAGS"]
    assert runtime.model_compiler_options() == {"xla_cpu_use_fusion_emitters": True}
    with monkeypatch.context() as m:  # emitters on for the process: nothing to turn back on
        m.setenv("XLA_FLAGS", "--xla_dump_to=/tmp/d")
        assert runtime.model_compiler_options() is None
    with monkeypatch.context() as m:  # a GPU's: Triton's GEMMs off, unless XLA_FLAGS says either way
        m.setattr(jax, "default_backend", lambda: "gpu")
        assert runtime.model_compiler_options() == {"xla_gpu_enable_triton_gemm": False}
        m.setenv("XLA_FLAGS", "--xla_gpu_enable_triton_gemm=true")
        assert runtime.model_compiler_options() is None
    x = jnp.asarray(np.random.default_rng(0).normal(size=(2, 1, 32, 64)), jnp.float32)
    t = time.perf_counter()
    total = runtime.jit_model(lambda a: jnp.sum(jnp.square(a)) + 3.0).lower(x).compile()(x)
    assert time.perf_counter() - t < 3.0
    assert float(total) == pytest.approx(float(np.sum(np.square(np.asarray(x)))) + 3.0, rel=1e-5)


def test_data_parallel_step_equals_single_device(data_dir, tmp_path):
    script = DATA_PARALLEL_SCRIPT.format(tests=os.path.dirname(__file__), data=data_dir, tmp=str(tmp_path))
    env = dict(os.environ, JAX_PLATFORMS="cpu",
               XLA_FLAGS="--xla_cpu_use_fusion_emitters=false --xla_force_host_platform_device_count=4")
    proc = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    line = next(x for x in proc.stdout.splitlines() if x.startswith("RESULT "))
    result = json.loads(line[len("RESULT "):])
    for model, runs in result.items():
        for name, r in runs.items():
            # Same batch, same key: loss and gradient agree to float32 reduction-order noise. Adam divides by
            # sqrt(v), which magnifies that noise for near-zero gradients, so parameters are compared against
            # the step size: a missing all-reduce (each device stepping on its own quarter) moves them by ~lr.
            assert abs(r["loss"] - r["loss_one"]) < 1e-5 * max(1.0, abs(r["loss_one"])), (model, name, r)
            assert abs(r["grad_norm"] - r["grad_norm_one"]) < 1e-4 * r["grad_norm_one"], (model, name, r)
            assert r["max_param_diff"] < 0.1 * r["lr"], (model, name, r)


def test_video_head_runs_on_every_window_only_where_a_batch_may_lack_actions(data_dir):
    cfg = tiny_config(data_dir, "unused")  # one task used as video only
    languages = ("a task",)
    mixed = programs.build(cfg, "finetune", programs.data_files(cfg), languages, latent_scale=1.0)
    assert mixed.setup.actionless_windows and any(s.actionless for s in mixed.sources)
    robot = dataclasses.replace(cfg, data=dataclasses.replace(cfg.data, actionless_tasks=()))
    files = programs.data_files(robot)
    assert files.video == () and not any(hdf5.file_actionless(p) for p in files.robot)
    assert not programs.build(robot, "finetune", files, languages, latent_scale=1.0).setup.actionless_windows
    assert programs.build(robot, "finetune", files, languages, latent_scale=1.0,
                          actionless_windows=True).setup.actionless_windows  # what benchmarks ask for
    assert hdf5.file_actionless(os.path.join(data_dir, "missing.hdf5"))  # unreadable: assume the worst
    # What the loader reads: every frame for SVA, the observation frames alone for DP-Tr.
    assert mixed.frames_read is None
    dp = programs.build(dataclasses.replace(robot, model="dp_tr"), "finetune", files, languages)
    assert dp.frames_read == (robot.dp.n_obs_steps, 0)


def test_loader_bench_measures_the_stage_loader_now_and_as_before(data_dir, tmp_path, capsys):
    out = tmp_path / "loader.json"
    argv = ["loader", "--preset", "tiny", "--data-dir", data_dir, "--batches", "3", "--warmup", "1",
            "--workers", "1", "2", "--launch-probe", "--out", str(out)]
    bench.main(argv)
    doc = json.loads(out.read_text())
    assert doc["model"] == "dp_tr" and doc["frames_read"] == [2, 0] and not doc["latent_cache"]
    assert doc["data_dir"] == data_dir and doc["epoch_windows"] > 0 and doc["worker_processes"] is False
    now, before = doc["variants"]["now"], doc["variants"]["before"]
    # Now: uint8 images, the two observation frames alone; before: float32 images, so four times the bytes.
    assert now["bytes_per_batch"] * 3 < before["bytes_per_batch"]
    assert now["to_device_ms_one_buffer"] > 0 and now["to_device_ms_small_array"] > 0 and now["arrays_per_batch"] >= 2
    assert all(row[f"batches_per_s_{w}_workers"] > 0 and row["host_ms_per_batch"] > 0
               for row in (now, before) for w in (1, 2))
    # --launch-probe: a small program's launch, alone and beside each worker count's loader
    assert all(row[k] > 0 for row in (now, before) for k in ("launch_ms_alone", "launch_ms_1_workers", "launch_ms_2_workers"))
    bench.main(["loader", "--preset", "tiny", "--model", "sva", "--data-dir", data_dir, "--batches", "2",
                "--warmup", "0", "--no-before", "--steps", "2", "--processes", "True", "--out", str(out)])
    doc = json.loads(out.read_text())
    assert doc["latent_cache"] and doc["frames_read"] is None and list(doc["variants"]) == ["now"]
    assert doc["worker_processes"] is True  # --processes True: the loader's workers (and the step loop's) processes
    # --steps: the finetune step in the trainer's loop on a fixed batch, beside the loader, fed by it
    loop = doc["step_loop"]
    assert loop["steps"] == 2 and loop["compile_s"] > 0 and loop["batch_size"] == doc["batch_size"]
    for feed in bench.STEP_FEEDS:
        row = loop[feed]
        assert row["ms_per_step"] > 0 and row["dispatch_ms"] > 0, (feed, row)
        assert row["input_ms"] + row["dispatch_ms"] + row["device_ms"] <= row["ms_per_step"] * 1.01, (feed, row)
    assert loop["loader"]["input_ms"] > loop["fixed"]["input_ms"]  # the loader's batch and its copy, per step
    line = refused_in_one_line(bench.main, ["loader", "--workers", "0"], capsys)
    assert line.startswith("error: Error parsing LoaderBench: --batches must be"), line
    line = refused_in_one_line(bench.main, ["loader", "--stage", "vae"], capsys)  # DP-Tr has no vae stage
    assert "--stage vae: --model dp_tr trains only the stages ['finetune']" in line, line

"""``python -m sva_jax.bench sim``: one entry per scene of the suite, written as it goes; bad flags refused."""

import json

import numpy as np
import pytest

from conftest import exit_code, refused_in_one_line
from sva_jax import bench


def test_sim_bench_measures_each_chosen_scene_into_the_json(tmp_path):
    out = tmp_path / "sim.json"
    code = exit_code(bench.main, ["sim", "--suite", "tiny", "--scenes", "TINY_KITCHEN", "--batch-sizes", "2",
                                  "--steps", "2", "--render-batch", "2", "--image-size", "16",
                                  "--render-repeats", "1", "--expert-episodes", "0", "--out", str(out)])
    assert code == 0
    doc = json.loads(out.read_text())
    assert doc["suite"] == "tiny" and list(doc["scenes"]) == ["TINY_KITCHEN"]
    row = doc["scenes"]["TINY_KITCHEN"]
    assert row["tasks"] == 6 and row["physics"]["2"]["steps_per_s"] > 0
    physics = row["physics"]["2"]
    # the objects rest on the table: some slots touch
    assert physics["contact_slots"] > 0 and 0 < physics["contacts_touching"] <= physics["contact_slots"]
    assert row["render"]["frames_per_s"] > 0 and row["render"]["image_size"] == 16
    assert row["expert"] == {}  # --expert-episodes 0: no expert run


def test_contact_counts_are_slots_and_touching_ones_per_world():
    import types

    contact = types.SimpleNamespace(dist=np.array([[-0.01, 0.0, 0.2, 0.5], [0.3, 0.1, -0.2, 0.4]]))
    data = types.SimpleNamespace(_impl=types.SimpleNamespace(contact=contact))
    assert bench.contact_counts(data) == {"contact_slots": 4, "contacts_touching": 1.5}


@pytest.mark.parametrize("argv, names", [
    (["sim", "--suite", "libero90", "--scenes", "NOPE"], "--scenes: ['NOPE'] not in suite 'libero90'"),
    (["sim", "--suite", "nope"], "--suite: unknown suite 'nope'"),
    (["nope"], "usage: python -m sva_jax.bench"),
    (["models", "--profile-steps", "-1"], "Error parsing ModelBench: --profile-steps must be >= 0"),
    (["models", "--predict-batch", "0"], "Error parsing ModelBench: --predict-batch must be >= 1"),
])
def test_bench_refuses_bad_flags_in_one_line_before_compiling(argv, names, tmp_path, capsys):
    line = refused_in_one_line(bench.main, argv + ["--out", str(tmp_path / "x.json")] if argv[0] == "sim" else argv,
                               capsys)
    assert line.startswith(f"error: {names}"), line
    assert not (tmp_path / "x.json").exists()


def _write_trace(folder, events):
    import gzip
    path = folder / "plugins" / "profile" / "run" / "perfetto_trace.json.gz"
    path.parent.mkdir(parents=True)
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": events}, f)


def test_profile_summary_counts_each_gpu_kernel_once_per_step_by_kind(tmp_path):
    meta = [{"ph": "M", "name": "process_name", "pid": 1, "args": {"name": "/device:GPU:0"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 7, "args": {"name": "Stream #13(Compute)"}},
            {"ph": "M", "name": "thread_name", "pid": 1, "tid": 8, "args": {"name": "XLA Ops"}},
            {"ph": "M", "name": "process_name", "pid": 2, "args": {"name": "/host:CPU"}}]
    def ev(pid, tid, name, op, dur):
        return {"ph": "X", "pid": pid, "tid": tid, "name": name, "dur": dur, "args": {"hlo_op": op}}
    kernels = [ev(1, 7, "sm90_xmma_gemm_bf16bf16_bf16f32", "cublas-gemm.3", 2000.0),
               ev(1, 7, "nvjet_sm90_tst_128x160_64x5_2x1_v_bz_NNT", "command_buffer_9", 1000.0),  # cuBLAS
               ev(1, 7, "loop_compare_convert_select_fusion", "command_buffer_9", 300.0),  # not a convolution
               ev(1, 7, "loop_add_fusion", "add_fusion.1", 100.0),
               ev(1, 7, "flash_fwd_kernel", "custom-call.2", 1100.0)]
    ops_line = [ev(1, 8, "cublas-gemm.3", "cublas-gemm.3", 3000.0)]  # the same work, per op: not counted again
    host = [ev(2, 9, "dot.1", "dot.1", 99_000.0)]  # host XLA events are ignored when a device traced
    _write_trace(tmp_path, meta + kernels * 2 + ops_line * 2 + host)  # two steps
    prof = bench.summarize_trace(str(tmp_path), steps=2, top=2)
    assert prof["source"] == "device"
    assert prof["busy_ms_per_step"] == pytest.approx(4.5)
    assert prof["by_kind_ms"] == pytest.approx({"matmul": 3.0, "attention": 1.1, "other": 0.4})
    assert list(prof["by_kind_ms"]) == ["matmul", "attention", "other"]  # largest first
    assert [k["name"] for k in prof["kernels"]] == ["sm90_xmma_gemm_bf16bf16_bf16f32", "flash_fwd_kernel"]
    assert prof["kernels"][0]["calls_per_step"] == 1
    assert prof["hlo_ops"][0] == {"op": "cublas-gemm.3", "ms": pytest.approx(2.0)}
    assert prof["hlo_ops"][1] == {"op": "command_buffer_9", "ms": pytest.approx(1.3)}  # kernels of one op add up


def test_profile_summary_of_a_real_cpu_trace_finds_the_matmul(tmp_path):
    import jax
    import jax.numpy as jnp
    f = jax.jit(lambda x: jnp.tanh(x @ x).sum())
    x = jnp.ones((256, 256))
    f(x).block_until_ready()
    with jax.profiler.trace(str(tmp_path), create_perfetto_trace=True):
        for _ in range(2):
            f(x).block_until_ready()
    prof = bench.summarize_trace(str(tmp_path), steps=2)
    assert prof["source"] == "host" and prof["busy_ms_per_step"] > 0
    assert prof["by_kind_ms"].get("matmul", 0) > 0
    with pytest.raises(FileNotFoundError, match="no perfetto_trace"):
        bench.summarize_trace(str(tmp_path / "empty"), steps=1)


def test_step_compile_experiment_records_the_step_with_its_options(tmp_path, monkeypatch):
    """experiments.step_compile at the tiny preset: the step as the trainer compiles it (the CPU's fusion
    emitters back on for it), one row appended per run. (Its ``process_flags`` variant, the same step under
    the process's flags alone, takes three times as long to compile: a benchmark, not run here.)"""
    from experiments import step_compile

    monkeypatch.setenv("SVA_JAX_CACHE", "0")  # what the experiment sets for itself, undone after the test
    out = tmp_path / "compile.json"
    out.write_text(json.dumps([{"earlier": "row"}]))
    step_compile.main(["--preset", "tiny", "--models", "dp", "--batch-size", "2", "--variants", "model_options",
                       "--option-sets", "xla_no_such_option=1", "--timed-steps", "2", "--out", str(out)])
    rows = json.loads(out.read_text())
    assert rows[0] == {"earlier": "row"} and len(rows) == 3  # appended to what was there
    row = rows[1]
    assert (row["model"], row["variant"], row["batch_size"]) == ("dp", "model_options", 2)
    assert row["compiler_options"] == {"xla_cpu_use_fusion_emitters": True}
    assert row["compile_s"] > 0 and row["loss"] > 0 and row["grad_norm"] > 0
    assert row["timed_steps"] == 2 and row["step_ms"] > 0 and row["stage"] == "finetune"
    assert row["temp_bytes"] > 0 and row["argument_bytes"] > 0  # XLA's memory analysis of the step
    assert row["model_flops"] > 0  # counted on the step's jaxpr, as the trainer's MFU is
    # an option set is compiled on top of the trainer's options; one XLA does not know is a row with its error
    bad = rows[2]
    assert bad["compiler_options"] == {"xla_cpu_use_fusion_emitters": True, "xla_no_such_option": 1}
    assert "xla_no_such_option" in bad["error"] and "compile_s" not in bad


def test_step_compile_compiles_another_stages_step(tmp_path, monkeypatch, capsys):
    """``--stages vae``: the VAE's step on frames at that stage's batch (what an out-of-memory VAE stage on a
    GPU is measured with), here compiled and measured only (``--compile-only``: no loss); a stage the model
    does not have, or steps to time without running them, is one error line naming the flag."""
    from experiments import step_compile

    monkeypatch.setenv("SVA_JAX_CACHE", "0")
    out = tmp_path / "compile.json"
    step_compile.main(["--preset", "tiny", "--models", "sva", "--stages", "vae", "--batch-size", "4",
                       "--variants", "model_options", "--compile-only", "--out", str(out)])
    (row,) = json.loads(out.read_text())
    assert (row["stage"], row["batch_size"]) == ("vae", 4)
    assert row["loss"] is None and row["step_ms"] is None and row["temp_bytes"] > 0 and row["model_flops"] > 0
    line = refused_in_one_line(step_compile.main, ["--preset", "tiny", "--compile-only", "--timed-steps", "2"], capsys)
    assert "--timed-steps" in line
    line = refused_in_one_line(step_compile.main, ["--preset", "tiny", "--models", "dp", "--stages", "vae"], capsys)
    assert "--stages" in line and "vae" in line


def test_step_compile_option_sets_parse_as_typed_values():
    from experiments import step_compile

    assert step_compile.parse_options("a=true,b=0,c=2.5,d=x") == {"a": True, "b": 0, "c": 2.5, "d": "x"}
    for text in ("a", "a=", "=1", "a=1,,b=2"):
        with pytest.raises(ValueError, match="is not key=value"):
            step_compile.parse_options(text)


def test_model_bench_takes_training_flags_on_top_of_the_preset(capsys):
    """``--train-flags`` changes the benched model as the trainer's flags would (here the dropout and the
    attention kernel: the before / after of a model option in one call); a bad flag is one error line."""
    inputs = bench.step_inputs(bench.ModelBench(preset="tiny", model="sva", batch_size=2, inference_steps=1,
                                                train_flags="--sva.transformer.dropout 0.25 --bf16"))
    assert inputs.cfg.sva.transformer.dropout == 0.25 and inputs.cfg.bf16 and inputs.cfg.preset == "tiny"
    assert inputs.cfg.finetune.batch_size == 2  # the bench's own batch still applies
    bad = bench.ModelBench(preset="tiny", model="sva", train_flags="--no-such-flag 1")
    line = refused_in_one_line(bench.step_inputs, bad, capsys)
    assert "--no-such-flag" in line


def test_predictor_inputs_repeat_the_batch_to_the_predictors_batch():
    """--predict-batch 90 (the held-out evaluation's scene batch) from a bench batch of 2: its rows in turn,
    each with its own instruction vector."""
    rng = np.random.default_rng(0)
    images = {"history": rng.normal(size=(2, 3, 4, 4, 3)), "trace": rng.normal(size=(2, 4, 4, 3)),
              "language_id": np.array([1, 0])}
    text = np.arange(6.0).reshape(2, 3)
    history, trace, lang = bench.predictor_inputs(images, text, 5)
    assert history.shape == (5, 3, 4, 4, 3) and trace.shape == (5, 4, 4, 3) and lang.shape == (5, 3)
    np.testing.assert_allclose(np.asarray(history)[[0, 2, 4]], np.repeat(images["history"][:1], 3, 0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(trace)[3], images["trace"][1], rtol=1e-6)
    assert np.asarray(lang)[:, 0].tolist() == [3.0, 0.0, 3.0, 0.0, 3.0]
    assert bench.predictor_inputs(images, text, 1)[0].shape[0] == 1


@pytest.mark.slow
def test_model_bench_times_the_step_and_the_predictors_at_their_batch(tmp_path):
    """The models bench end to end at the tiny preset: the step, then both predictors at --predict-batch,
    each figure in the JSON it writes as it goes."""
    out = tmp_path / "bench.json"
    results = bench.bench_models(bench.ModelBench(preset="tiny", model="sva", batch_size=2, train_steps=1,
                                                  latency_repeats=1, inference_steps=2, predict_batch=3,
                                                  out=str(out)))
    assert json.loads(out.read_text()) == json.loads(json.dumps(results))
    assert results["train"]["batch_size"] == 2 and results["train"]["step_s"] > 0
    for name in ("predict_actions", "predict_video_and_actions"):
        assert results[name]["batch"] == 3 and results[name]["latency_s"] > 0, name


def test_step_bytes_experiment_counts_what_a_variant_moves(tmp_path, monkeypatch):
    """experiments.step_bytes at the tiny preset: XLA's FLOPs and bytes of the compiled step, one row per
    variant; a variant without dropout's random masks moves fewer bytes than the step with them."""
    from experiments import step_bytes

    monkeypatch.setenv("SVA_JAX_CACHE", "0")
    out = tmp_path / "bytes.json"
    for flags in ("--sva.transformer.dropout 0.1", "--sva.transformer.dropout 0"):
        step_bytes.main(["--preset", "tiny", "--batch-size", "2", f"--train-flags={flags}", "--out", str(out)])
    rows = json.loads(out.read_text())
    assert [r["train_flags"] for r in rows] == ["--sva.transformer.dropout 0.1", "--sva.transformer.dropout 0"]
    assert all(r["flops"] > 0 and r["bytes_accessed"] > 0 and r["batch_size"] == 2 for r in rows)
    assert rows[1]["bytes_accessed"] < rows[0]["bytes_accessed"]

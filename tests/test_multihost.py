"""Two CPU processes joined by jax.distributed on loopback: the trainer's host barriers hold.

Process 0 is slowed down wherever it writes (data generation, wiping and creating the run folder, a
stage's done.json), so a missing barrier lets process 1 run ahead and see the folder unfinished.
"""

import os
import socket
import subprocess
import sys
import textwrap
import time

import pytest

CHILD = textwrap.dedent('''
    import os, sys, time
    rank = int(os.environ["JAX_PROCESS_ID"])
    import jax
    from sva_jax.data import generate, hdf5
    from sva_jax.suite import get_suite
    from sva_jax.train import checkpoint, sharding, trainer
    from sva_jax.train.__main__ import parse

    assert sharding.maybe_initialize_distributed() and jax.process_count() == 2
    data, run = sys.argv[1], sys.argv[2]
    names = [t.name for t in get_suite("tiny")]

    def slowly(fn):
        def slow(*args, **kwargs):
            time.sleep(2.0)
            return fn(*args, **kwargs)
        return slow

    def fake_generate(gcfg, todo=None):
        os.makedirs(gcfg.out, exist_ok=True)
        for name in names:
            hdf5.write_episodes(generate.task_path(gcfg.out, name), [hdf5.synthetic_episode(12, (8, 8))],
                                hdf5.DatasetAttrs(name, name), masks={"train": [0], "valid": [0]})

    if rank == 0:
        trainer.generate_lib.generate = slowly(fake_generate)
        checkpoint.shutil.rmtree = slowly(checkpoint.shutil.rmtree)
        checkpoint.write_json = slowly(checkpoint.write_json)
    else:
        trainer.generate_lib.generate = lambda gcfg: sys.exit("process 1 generated data")

    cfg = parse(["--preset", "tiny", "--data.data-dir", data, "--run-dir", run, "--overwrite"])
    trainer.ensure_dataset(cfg)
    assert all(generate.is_complete(generate.task_path(data, n)) for n in names), f"{rank}: data not ready"
    run_dir = checkpoint.prepare_run_dir(cfg)
    assert not os.path.exists(os.path.join(run, "stale.txt")), f"{rank}: run folder not wiped yet"
    assert os.path.exists(os.path.join(run, "config.json")), f"{rank}: run folder not created yet"
    if rank == 0:
        os.makedirs(os.path.join(run_dir, "vae"))  # the stage's checkpoints made it, in the trainer
    checkpoint.mark_stage_done(run_dir, "vae", {"step": 3})
    assert checkpoint.stage_done(run_dir, "vae") == {"step": 3}, f"{rank}: done.json not there yet"
    print("OK", rank, flush=True)
''')


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_barriers_around_data_run_folder_and_stage_end(tmp_path):
    data, run = tmp_path / "data", tmp_path / "run"
    os.makedirs(run / "vae")
    (run / "stale.txt").write_text("from an earlier run")
    (run / "vae" / "done.json").write_text('{"step": 1}')
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    port = _free_port()
    procs = []
    for rank in range(2):
        env = dict(os.environ, JAX_PLATFORMS="cpu", JAX_COORDINATOR_ADDRESS=f"127.0.0.1:{port}",
                   JAX_NUM_PROCESSES="2", JAX_PROCESS_ID=str(rank), PYTHONPATH=repo)
        with open(tmp_path / f"out{rank}", "w") as out, open(tmp_path / f"err{rank}", "w") as err:
            procs.append(subprocess.Popen([sys.executable, "-c", CHILD, str(data), str(run)], cwd=repo, env=env,
                                          stdout=out, stderr=err))
    deadline = time.monotonic() + 300
    try:
        # A process that fails leaves the other waiting at a barrier: stop it then.
        while any(p.poll() is None for p in procs) and time.monotonic() < deadline:
            if any(p.poll() not in (None, 0) for p in procs):
                break
            time.sleep(0.5)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
    for rank, p in enumerate(procs):
        p.wait()
        out, err = (tmp_path / f"out{rank}").read_text(), (tmp_path / f"err{rank}").read_text()
        assert p.returncode == 0 and f"OK {rank}" in out, f"process {rank} (exit {p.returncode}):\n{err[-3000:]}"

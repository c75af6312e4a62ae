"""Every command in README's bash blocks runs as written, with tiny budgets and data; the
commands of one block run in order in one folder, as a user would type them."""

import re
import shlex
import socket
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"

# appended to each script's command line (argparse keeps the last value of a flag)
SMALL_EVAL = ["--eval-batches", "1", "--train.eval_batch_size", "256", "--train.bn_batches", "1"]
TINY = {
    "train_ngsim": ["--max-steps", "4", "--batch-size", "16", "--eval-every", "2", *SMALL_EVAL, "--no-progress"],
    "ablation": ["--max-steps", "4", "--batch-size", "16", "--eval-every", "2", *SMALL_EVAL, "--seeds", "0",
                 "--no-progress"],
    "make_synthetic": ["--minutes", "0.3"],
    "evaluate": ["--no-progress"],
}


def readme_blocks() -> list[list[str]]:
    """The command lines of each of README's bash blocks; the processes of one multi-process
    run (consecutive lines with --coordinator) are one entry, joined by " & "."""
    blocks = []
    for block in re.findall(r"```bash\n(.*?)```", README.read_text(), flags=re.S):
        lines = []
        for line in block.splitlines():
            line = line.split("  #")[0].strip()
            if line and not line.startswith(("pip install", "python -m pytest")):
                if "--coordinator" in line and lines and "--coordinator" in lines[-1]:
                    lines[-1] += " & " + line
                else:
                    lines.append(line)
        if lines:
            blocks.append(lines)
    return blocks


def test_the_readme_has_the_commands_it_promises():
    cmds = [c for b in readme_blocks() for c in b]
    assert "python -m experiments.train_ngsim" in cmds  # the Quick start's main job
    assert {c.split()[2] for c in cmds} >= {"experiments.train_ngsim", "experiments.prepare_ngsim",
                                            "experiments.make_synthetic", "experiments.ablation",
                                            "experiments.evaluate", "experiments.compare", "experiments.plot"}
    assert "python -m experiments.train_ngsim --preset paper" in README.read_text()
    text = README.read_text()
    assert "pip install -e '.[dev]'" in text and "python -m pytest -n 2" in text
    ci = (ROOT / ".ci" / "run").read_text()
    assert "pip install --quiet -e '.[dev]'" in ci and "python -m pytest -n 2" in ci


def test_the_readme_is_a_guide_of_at_most_300_lines():
    assert len(README.read_text().splitlines()) <= 300


@pytest.mark.parametrize("block", range(len(readme_blocks())))
@pytest.mark.slow
def test_readme_commands_run(block, synth_dir, tmp_path):
    for cmd in readme_blocks()[block]:
        if " & " in cmd:  # the processes of one run, started together on a free port
            with socket.socket() as s:
                s.bind(("127.0.0.1", 0))
                port = s.getsockname()[1]
            procs = [_start(part.replace("127.0.0.1:7777", f"127.0.0.1:{port}"), synth_dir, tmp_path)
                     for part in cmd.split(" & ")]
        else:
            procs = [_start(cmd, synth_dir, tmp_path)]
        for p in procs:
            out, err = p.communicate(timeout=900)
            assert p.returncode == 0, (cmd, err[-2000:])


def _start(cmd, synth_dir, tmp_path):
    argv = shlex.split(cmd)
    script = argv[2].split(".")[1]
    subst = {"~/ngsim/cache": str(tmp_path / "cache"), "~/ngsim": str(synth_dir), "~/ngsim/i80": str(synth_dir),
             "DIR": str(tmp_path / "synthetic")}
    argv = [subst.get(a, a) for a in argv]
    if script in ("train_ngsim", "ablation") and "--data-dir" not in argv:
        argv += ["--data-dir", str(synth_dir)]
    argv = [sys.executable if a == "python" else a for a in argv] + TINY.get(script, [])
    return subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=tmp_path)

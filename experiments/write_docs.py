"""Writes the generated documents: docs/cli.md (every script's flags, from its --help) and the
results (docs/results.md, and README's results table) from the sweeps' JSON in results/.

    python -m experiments.write_docs                                        # both, from results/*.json
    python -m experiments.write_docs --sweep synthetic=runs/sweep-synthetic # take a sweep's ablation.json first
    python -m experiments.write_docs --add synthetic=runs/sweep-more        # add another sweep's variants to it
    python -m experiments.write_docs --bench bench.json                     # and experiments.bench's figures
    python -m experiments.write_docs --compare us101=cmp.json               # and experiments.compare's --json

No figure in the results is typed by hand: each is read from results/<name>.json, a copy of
a sweep's ablation.json (which records its command, date and commit), or of several sweeps of
the same data, seeds and budget, each variant's row with the command that trained it. tests/test_docs.py
checks that the committed documents are what this command writes.
"""

import argparse
import contextlib
import importlib
import io
import json
import os
import re
import shutil
import sys
from pathlib import Path

from gisnet_jax.ablation import VARIANTS
from gisnet_jax.cli import run_cli
from gisnet_jax.compare import compare_table_md
from gisnet_jax.errors import GisnetError
from gisnet_jax.io import write_json

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "results"
# the scripts of docs/cli.md, in its order; those with config flags show every flag (--help-all)
SCRIPTS = ("train_ngsim", "ablation", "evaluate", "predict", "prepare_ngsim", "make_synthetic", "plot", "compare",
           "probe", "bench", "time_tests", "write_docs")
# the sweeps of the results table, in its order, with the title of their data
SWEEPS = {"synthetic": "the embedded synthetic default (5 simulated minutes of US-101-like traffic)",
          "us101": "the real US-101 slice (../shared/ngsim, 370 vehicles)"}
README_START, README_END = "<!-- results table: python -m experiments.write_docs -->", "<!-- end of results table -->"
BENCH_START, BENCH_END = "<!-- benchmark: python -m experiments.write_docs -->", "<!-- end of benchmark -->"
BENCH = RESULTS / "bench" / "bench.json"  # experiments.bench's figures, copied by --bench
TESTS_START, TESTS_END = "<!-- test tiers: python -m experiments.write_docs -->", "<!-- end of test tiers -->"
TESTS = RESULTS / "tests.json"  # python -m experiments.time_tests --json results/tests.json


def script_help(name: str) -> str:
    """What `python -m experiments.<name> --help-all` (or --help) prints, 100 columns wide."""
    mod = importlib.import_module(f"experiments.{name}")
    argv0, columns = sys.argv[0], os.environ.get("COLUMNS")
    sys.argv[0], os.environ["COLUMNS"] = f"python -m experiments.{name}", "100"
    out = io.StringIO()
    try:
        for flag in ("--help-all", "--help"):
            out = io.StringIO()
            with contextlib.redirect_stdout(out), contextlib.redirect_stderr(io.StringIO()):
                try:
                    mod.main([flag])
                except SystemExit as e:
                    if e.code == 0:
                        break
    finally:
        sys.argv[0] = argv0
        if columns is None:
            del os.environ["COLUMNS"]
        else:
            os.environ["COLUMNS"] = columns
    return out.getvalue()


def cli_reference() -> str:
    parts = ["# Command-line reference", "",
             "Written by `python -m experiments.write_docs` from each script's `--help-all` (or `--help`); do not "
             "edit by hand. Every configuration field is also a dotted flag (`--model.FIELD`, `--data.FIELD`, "
             "`--train.FIELD`); the fields, their checks and the presets live in `gisnet_jax/config.py` and "
             "`gisnet_jax/configs/`.", ""]
    for name in SCRIPTS:
        parts += [f"## `python -m experiments.{name}`", "", "```text", script_help(name).rstrip(), "```", ""]
    return "\n".join(parts)


def _row(name: str, v: dict, cv: dict | None) -> str:
    cells = [f"{m:.3f} ± {s:.3f}" for m, s in zip(v["mean_rmse_m"], v["std_rmse_m"])]
    ratio = f"{v['mean_rmse_m'][-1] / cv['mean_rmse_m'][-1]:.3f}" if cv else "—"
    return f"| {name} | " + " | ".join(cells) + f" | {ratio} |"


def load_compares() -> dict:
    """{sweep name: [experiments.compare's JSON, ...]} of results/compare/<sweep>-*.json."""
    out = {}
    for path in sorted((RESULTS / "compare").glob("*.json")):
        out.setdefault(path.stem.split("-", 1)[0], []).append(json.loads(path.read_text()))
    return out


def results_table(sweeps: dict, compares: dict | None = None, full: bool = True) -> str:
    """The results table (markdown) of the sweeps {name: ablation.json's dict}, each with the
    paired comparisons of results/compare/ (`compares`, default: those files). `full`: the
    neighbours' RMSE and the comparisons as tables (docs/results.md), else a line each (README)."""
    compares = load_compares() if compares is None else compares
    lines = []
    for name, res in sweeps.items():
        cv = res["variants"].get("cv")
        lines += [f"**{SWEEPS.get(name, name)}**: test RMSE (m), mean ± std over seeds {res['seeds']}, "
                  f"{res['variants'][next(iter(res['variants']))]['n_test']:,} test samples; "
                  f"{res['budget']['max_steps']:,} steps of {res['budget']['batch_size']} scenes; "
                  f"{res['date']}" + ("" if res.get("parts") else
                                      f", merged at commit {(res.get('git_commit') or 'unknown')[:7]}") + ".", "",
                  "| variant | 1 s | 2 s | 3 s | 4 s | 5 s | of CV at 5 s |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        lines += [_row(v, x, cv) for v, x in res["variants"].items()]
        joint = [(v, x) for v, x in res["variants"].items() if "mean_nbr_rmse_m" in x]
        cells = lambda x: [f"{m:.3f} ± {s:.3f}" for m, s in zip(x["mean_nbr_rmse_m"], x["std_nbr_rmse_m"])]
        if joint:  # the models that predict every vehicle: their neighbours' predictions too
            what = f"the grid's neighbours with a full 5 s future ({joint[0][1]['n_nbr']:,})"
            if full:
                lines += ["", f"Every vehicle of the scene, {what}, test RMSE (m):", "",
                          "| variant | 1 s | 2 s | 3 s | 4 s | 5 s |", "| --- | --- | --- | --- | --- | --- |"]
                lines += [f"| {v} | " + " | ".join(cells(x)) + " |" for v, x in joint]
            else:  # one line: the means (their spread is in docs/results.md)
                means = lambda x: ", ".join(f"{m:.3f}" for m in x["mean_nbr_rmse_m"])
                lines += ["", f"Every vehicle of the scene, {what}, test RMSE 1-5 s (m): "
                          + "; ".join(f"{v} {means(x)}" for v, x in joint) + "."]
        if res.get("parts"):  # put together from sweeps of the same data and budget
            lines += ["", "Commands: " + "; ".join(f"`{p['command']}` ({', '.join(p['variants'])}; "
                                                   f"{p['date']}, commit {(p.get('git_commit') or 'unknown')[:7]})"
                                                   for p in res["parts"]), ""]
        else:
            lines += ["", f"Command: `{res['command']}`" if res.get("command") else "", ""]
        for c in compares.get(name, []):  # experiments.compare --json results/compare/<sweep>-<a>-<b>.json
            if full:
                lines += ["Paired over the test vehicles: " + compare_table_md(c).rstrip(), "",
                          f"Command: `{c['command']}`" if c.get("command") else "", ""]
            else:
                lines += [_compare_line(c), ""]
    return "\n".join(lines).rstrip() + "\n"


def _compare_line(c: dict) -> str:
    """One line of experiments.compare's figures: per horizon a against b and its 95% interval."""
    lo, hi = c["ci95_pct"]
    per = ", ".join(f"{j + 1} s {d:+.1f}% [{a:+.1f}, {b:+.1f}]" for j, (d, a, b) in enumerate(zip(c["diff_pct"], lo, hi)))
    return (f"`{c['a']}` against `{c['b']}`, paired over {c['vehicles']:,} test vehicles (seeds {c['seeds']}; "
            f"95% intervals over {c['draws']:,} redraws; `{c.get('command', 'python -m experiments.compare')}`): "
            f"{per}.")


# what two sweeps must share for their variants to stand in one table
SAME = ("seeds", "data", "preset", "budget", "options")


def _parts(res: dict) -> list:
    """The sweeps a results file was put together from: [{command, date, git_commit, variants}]."""
    return res.get("parts") or [{"command": res.get("command"), "date": res.get("date"),
                                 "git_commit": res.get("git_commit"), "variants": list(res["variants"])}]


def add_sweep(base: dict, extra: dict, where: str = "the sweep") -> dict:
    """`base` (a results file) with the variants of `extra` (another sweep's ablation.json) added:
    both must have the same seeds, data, preset, budget and options, and the variants they share
    the same figures (cv's always, which checks that both scored the same samples). A variant of
    `extra` that `base` does not have is added with the part that trained it recorded."""
    for key in SAME:
        if base.get(key) != extra.get(key):
            raise GisnetError(f"{where}: its {key} is {extra.get(key)!r}, the results file's {base.get(key)!r}; "
                              "only sweeps of the same data, seeds and budget share a table")
    shared = [v for v in extra["variants"] if v in base["variants"]]
    for v in shared:
        if base["variants"][v]["rmse_m_per_seed"] != extra["variants"][v]["rmse_m_per_seed"]:
            raise GisnetError(f"{where}: {v}'s figures differ from the results file's (other samples or code); "
                              "retrain the whole sweep instead")
    new = [v for v in extra["variants"] if v not in base["variants"]]
    if not new:
        raise GisnetError(f"{where}: no variant that the results file lacks (it has {', '.join(base['variants'])})")
    part = {"command": extra.get("command"), "date": extra.get("date"), "git_commit": extra.get("git_commit"),
            "variants": new}
    both = {**base["variants"], **{v: extra["variants"][v] for v in new}}
    order = {v: i for i, v in enumerate(VARIANTS)}  # the table in the ablation's order of variants
    return {**base, "variants": {v: both[v] for v in sorted(both, key=lambda v: order.get(v, len(order)))},
            "parts": [*_parts(base), part], "date": max(base["date"], extra["date"])}


def load_sweeps() -> dict:
    found = {p.stem: json.loads(p.read_text()) for p in sorted(RESULTS.glob("*.json")) if p != TESTS}  # sweeps only
    return {k: found[k] for k in [*[s for s in SWEEPS if s in found], *[s for s in found if s not in SWEEPS]]}


def results_doc(sweeps: dict) -> str:
    return "\n".join([
        "# Results", "",
        "Written by `python -m experiments.write_docs` from `results/*.json` (copies of the sweeps' "
        "`ablation.json`); do not edit by hand. Variants: `<model>` is the default preset, `<model>-paper` the "
        "paper's (`gisnet_jax/configs/`). Every run is scored on the test split, vehicles never seen in "
        "training; `cv` is constant velocity on the same samples.", "",
        results_table(sweeps).rstrip(), "",
        "Published (the paper's Table I, real NGSIM, not comparable with other data): "
        "docs/protocol.md; the per-seed figures are in the JSON files.", ""])


def bench_table(b: dict) -> str:
    """README's benchmark block from bench.json."""
    lines = [f"{b['date']}, {b['machine']}, JAX {b['jax']} on {b['backend']}; `{b.get('command', 'python -m experiments.bench')}`:",
             "", "| figure | value |", "| --- | --- |",
             f"| training, {b['model']}, batch {b['batch']}, {b['nbrs_per_scene']} neighbours, one device | "
             f"{b['train_samples_per_s']:,.0f} samples/s |"]
    for n, v in b.get("train_samples_per_s_devices", {}).items():
        if n != "1":
            lines.append(f"| the same on {n} CPU devices | {v:,.0f} samples/s |")
    others = {m: v for m, v in b.get("train_samples_per_s_models", {}).items() if m != b["model"]}
    if others:  # one row: gail_gru's steps are those of its GAIL phase
        lines.append(f"| training, the same batch, one device: {' / '.join(others)} | "
                     + " / ".join(f"{v:,.0f}" for v in others.values()) + " samples/s (×"
                     + " / ×".join(f"{v / b['train_samples_per_s']:.2f}" for v in others.values())
                     + f" of {b['model']}'s) |")
    if "sim_vehicle_s_per_s" in b:
        lines.append(f"| the replay simulator: gail_gru driving 1,024 scenes, {b['nbrs_per_scene']} neighbours each | "
                     f"{b['sim_vehicle_s_per_s']:,} simulated vehicle-seconds per second |")
    general = (f" (the general path, timed in turn: {b['infer_latency_ms_p50_general']} / "
               f"{b['infer_latency_ms_p99_general']} ms)" if "infer_latency_ms_p50_general" in b else "")
    n = b.get("infer_devices_b1024", 1)
    on_devices = f", on {n} CPU devices" if n > 1 else ""
    lines += [f"| one scene through the predictor, p50 / p99 | {b['infer_latency_ms_p50']} / "
              f"{b['infer_latency_ms_p99']} ms{general} |",
              f"| batches of 1,024 scenes{on_devices} | "
              f"{b['infer_samples_per_s_b1024']:,.0f} scenes/s |"]
    for key, what in (("prepare", "the six raw files"), ("prepare_combined", "the same traffic as one combined CSV")):
        if f"{key}_seconds" in b:
            lines.append(f"| preparing {what} ({b[f'{key}_input_gb']} GB, {b[f'{key}_rows']:,} rows) | "
                         f"{b[f'{key}_seconds']} s, peak {b[f'{key}_peak_rss_mb']:,} MB |")
    for m, r in b.get("default_run", {}).items():
        lines.append(f"| `train_ngsim --model {m}` on the embedded default, end to end ({r['train_steps']:,} steps) | "
                     f"{r['seconds'] / 60:.1f} min |")
    names = {"train_samples_per_s": "training", "infer_latency_ms_p50": "one scene (p50)",
             "infer_samples_per_s_b1024": "batches of 1,024"}
    label = lambda k: names.get(k) or k.replace("train_samples_per_s_", "training on ").replace("_", " ")
    for key, what in (("speedup_vs_torch", "eager"), ("speedup_vs_torch_compile", "torch.compile'd")):
        ratios = b.get(key, {})
        if ratios:  # one row per reference: each figure here over the reference's (>1: faster here)
            lines.append(f"| against the PyTorch {what} reference: {' / '.join(label(k) for k in ratios)} | "
                         + " / ".join(f"×{v}" for v in ratios.values()) + " |")
    for m, c in b.get("train_vs_torch", {}).items():  # another model's training against the reference's same model
        devices = c["train_samples_per_s_devices"]
        against = "; ".join(f"{' / '.join(f'×{v}' for v in c[key].values())} {what}"
                            for key, what in (("speedup_vs_torch", "eager"), ("speedup_vs_torch_compile", "torch.compile'd"))
                            if key in c)
        lines.append(f"| training, {m}, on {' / '.join(devices)} device(s), against the PyTorch reference's {m} | "
                     + " / ".join(f"{v:,.0f}" for v in devices.values()) + f" samples/s ({against}) |")
    return "\n".join(lines) + "\n"


def _replace_block(readme: str, start: str, end: str, body: str) -> str:
    pattern = re.compile(re.escape(start) + ".*?" + re.escape(end), re.S)
    if not pattern.search(readme):
        raise GisnetError(f"README.md has no generated block ({start} ... {end})")
    return pattern.sub(lambda _: f"{start}\n{body}{end}", readme)


def _minutes(seconds: float) -> str:
    m, s = divmod(round(seconds), 60)
    return f"{m} min {s} s"


TIER_TARGETS = {"full": 25, "not_slow": 5}  # minutes on 2 cores that each tier is to stay under


def tiers_line(t: dict) -> str:
    """README's sentence on the test tiers from experiments.time_tests's JSON.

    A tier is said to be under its target only where the figure measured is."""
    def n(name):
        tier, other = t[name], "the not-slow tier" if name == "full" else "the full suite"
        caches = {"empty": "from an empty compilation cache, as on a fresh machine",
                  "warm": f"with the compilation cache {other} left"}  # time_tests: the second tier run
        under = f"under {TIER_TARGETS[name]} minutes, " if tier["seconds"] < 60 * TIER_TARGETS[name] else ""
        cache = f", {caches[tier['compilation_cache']]}" if tier.get("compilation_cache") in caches else ""
        return f"{under}{tier['passed'] + tier['skipped']} tests in {_minutes(tier['seconds'])}{cache}"

    return (f"Step 3 is the full suite ({n('full')}; {t['date']}, {t['machine']}). `{t['not_slow']['command']}` "
            f"skips the end-to-end runs ({n('not_slow')}). Written by `python -m experiments.time_tests`.\n")


def readme_with_table(readme: str, sweeps: dict, bench: dict | None = None, tests: dict | None = None) -> str:
    readme = _replace_block(readme, README_START, README_END, results_table(sweeps, full=False))
    if bench is not None:
        readme = _replace_block(readme, BENCH_START, BENCH_END, bench_table(bench))
    if tests is not None:
        readme = _replace_block(readme, TESTS_START, TESTS_END, tiers_line(tests))
    return readme


def load_bench() -> dict | None:
    return json.loads(BENCH.read_text()) if BENCH.exists() else None


def load_tests() -> dict | None:
    return json.loads(TESTS.read_text()) if TESTS.exists() else None


def main(argv=None):
    p = argparse.ArgumentParser(prog="python -m experiments.write_docs", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--sweep", action="append", default=[], metavar="NAME=DIR",
                   help="copy DIR/ablation.json to results/NAME.json first")
    p.add_argument("--add", action="append", default=[], metavar="NAME=DIR",
                   help="add the variants of DIR/ablation.json that results/NAME.json lacks (same data, seeds and "
                        "budget; the variants both have must agree)")
    p.add_argument("--compare", action="append", default=[], metavar="SWEEP=FILE",
                   help="copy experiments.compare's --json FILE to results/compare/ first, shown under SWEEP's table")
    p.add_argument("--bench", metavar="FILE", help="copy experiments.bench's FILE (bench.json) to results/bench/ first")
    a = p.parse_args(argv)
    if a.bench:
        if not Path(a.bench).exists():
            raise GisnetError(f"--bench {a.bench}: no such file (python -m experiments.bench writes bench.json)")
        BENCH.parent.mkdir(parents=True, exist_ok=True)
        if Path(a.bench).resolve() != BENCH.resolve():  # already in place: nothing to copy
            shutil.copyfile(a.bench, BENCH)
    for item in a.sweep:
        name, _, folder = item.partition("=")
        src = Path(folder) / "ablation.json"
        if not name or not src.exists():
            raise GisnetError(f"--sweep {item}: expected NAME=DIR with DIR/ablation.json")
        RESULTS.mkdir(exist_ok=True)
        shutil.copyfile(src, RESULTS / f"{name}.json")
    for item in a.add:
        name, _, folder = item.partition("=")
        src, dst = Path(folder) / "ablation.json", RESULTS / f"{name}.json"
        if not name or not src.exists() or not dst.exists():
            raise GisnetError(f"--add {item}: expected NAME=DIR with results/NAME.json and DIR/ablation.json")
        merged = add_sweep(json.loads(dst.read_text()), json.loads(src.read_text()), f"--add {item}")
        write_json(dst, merged)
    for item in a.compare:
        name, _, file = item.partition("=")
        if name not in load_sweeps() or not Path(file).exists():
            raise GisnetError(f"--compare {item}: expected SWEEP=FILE with a sweep of results/ and experiments.compare's "
                              "--json FILE")
        res = json.loads(Path(file).read_text())
        (RESULTS / "compare").mkdir(exist_ok=True)
        a_name, b_name = Path(res["a"]).name, Path(res["b"]).name  # compare names them <sweep>/<variant>
        shutil.copyfile(file, RESULTS / "compare" / f"{name}-{a_name}-{b_name}.json")
    (ROOT / "docs" / "cli.md").write_text(cli_reference())
    sweeps = load_sweeps()
    (ROOT / "docs" / "results.md").write_text(results_doc(sweeps))
    readme = ROOT / "README.md"
    bench = load_bench()
    readme.write_text(readme_with_table(readme.read_text(), sweeps, bench, load_tests()))
    print(f"wrote docs/cli.md, docs/results.md and README's results table ({', '.join(sweeps) or 'no sweeps'})"
          + (f" and benchmark ({BENCH.relative_to(ROOT)})" if bench else ""))


if __name__ == "__main__":
    sys.exit(run_cli(main))

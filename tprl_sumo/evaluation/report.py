"""`tprl report`: the paper's figures and a markdown table from training runs and evaluations.

Inputs are directories: training runs (metrics.csv + config.toml), evaluations (metrics.json + eval.json), or
folders that contain them (searched recursively). Outputs in DIR:

- training_return.png: mean +- std over seeds of the training reward per algorithm and variant, against
  simulation steps (the mean over seeds of the cumulative `sim_steps` of each epoch; runs from before that
  column: per epoch). The paper's "overall reward mean"; we plot reward per 1000 simulation steps, defined for
  every epoch, since an epoch may end before an episode does;
- training_return_wall.png: the same reward against wall time [min] (`wall_s`), one line per run, coloured per
  variant (not written when a run has no `wall_s`);
- training_rules.png: the same as training_return.png for each rule's reward (the paper's R1 and R2 curves);
- test_metrics.png: box plots across seeds per variant of the test metrics (compliance per rule, emergency-brake
  rate, time cost), with the rule-based policy as a reference line;
- robustness.png: each rule's robustness over time in one evaluation (the first whose trace.csv has it);
- results.md: the tables: training (last epoch; wall time and processes per run), test (mean +- std per group
  and one row per evaluation; time cost relative to the rule-based reference's on the same scenario and laps,
  accepted lane changes per lap).
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from tprl_sumo.envs.variants import VARIANTS
from tprl_sumo.errors import UserError
from tprl_sumo.layout import EpisodeDir, RunDir, read_csv_rows, read_json, read_toml

__all__ = ["report", "find_inputs", "VARIANT_ORDER"]

VARIANT_ORDER = VARIANTS  # the order of figures and tables


def find_inputs(paths: list[str | Path]) -> tuple[list[Path], list[Path]]:
    """(training run dirs, evaluation dirs) found in or under `paths`."""
    runs, evals = [], []
    for p in map(Path, paths):
        if not p.exists():
            raise UserError(f"{p}: no such directory")
        cands = [p] + [q for q in sorted(p.rglob("*")) if q.is_dir()] if p.is_dir() else []
        if not p.is_dir():
            raise UserError(f"{p}: not a directory (give training run or evaluation directories)")
        for d in cands:
            if RunDir(d).is_run():
                runs.append(d)
            elif EpisodeDir(d).is_evaluation():
                evals.append(d)
    if not runs and not evals:
        raise UserError(f"no training runs (metrics.csv + config.toml) or evaluations (metrics.json + eval.json) "
                        f"in {', '.join(map(str, paths))}")
    return sorted(set(runs)), sorted(set(evals))


def _read_run(d: Path) -> dict[str, Any]:
    try:
        run = RunDir(d)
        cfg = read_toml(run.config)
        rows = read_csv_rows(run.metrics)
        summary = read_json(run.summary) if run.summary.is_file() else {}  # written when a training finishes
    except (OSError, ValueError) as exc:
        raise UserError(f"{d}: cannot read the run ({exc})") from None
    algo = cfg.get("run", {}).get("algo", "?")
    variant = cfg.get("env", {}).get("variant", "?")
    seed = cfg.get("run", {}).get("seed", "?")
    rules = [c[3:] for c in (rows[0].keys() if rows else []) if c.startswith("ep_") and c not in ("ep_return",
                                                                                                  "ep_len_sim")]
    return {"dir": d, "algo": algo, "variant": variant, "seed": seed, "rows": rows, "rules": rules,
            "summary": summary}


def _read_eval(d: Path) -> dict[str, Any]:
    try:
        files = EpisodeDir(d)
        metrics = read_json(files.metrics)
        info = read_json(files.info)
    except (OSError, ValueError) as exc:
        raise UserError(f"{d}: cannot read the evaluation ({exc})") from None
    pol = info.get("policy", {})
    if pol.get("kind") == "learned":  # sampled commands are another policy than the greedy one: own group
        algo = pol.get("algo", "?") + (" sampled" if pol.get("actions") == "sample" else "")
        key = (algo, pol.get("variant", "?"))
    else:
        key = ("baseline", pol.get("policy", "?"))
    return {"dir": d, "key": key, "seed": pol.get("seed"), "scenario": info.get("scenario"), "metrics": metrics}


def _num(v: Any) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return math.nan
    return x


def _nan_mean_std(data: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Mean and std over axis 0, ignoring NaN (NaN where a column has no value)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        return np.nanmean(data, axis=0), np.nanstd(data, axis=0)


def _curve(runs: list[dict], column: str, x_column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, mean, std) over runs of a metrics column per epoch, x the mean over runs of `x_column` (the seeds of a
    group share the epoch grid); NaN where a run lacks the value."""
    n = max(len(r["rows"]) for r in runs)
    data = np.full((2, len(runs), n), np.nan)
    for i, r in enumerate(runs):
        for j, row in enumerate(r["rows"]):
            data[:, i, j] = _num(row.get(x_column)), _num(row.get(column))
    x = _nan_mean_std(data[0])[0]
    mean, std = _nan_mean_std(data[1])
    return x, mean, std


def _column(runs: list[dict], new: str, old: str) -> str:
    """`new` when every run logged it, else `old` (runs from before the column existed)."""
    return new if runs and all(r["rows"] and new in r["rows"][0] for r in runs) else old


def _x_axis(runs: list[dict]) -> tuple[str, str]:
    """(column, axis label) of the training curves' x axis: simulation steps, per epoch for runs from before
    `sim_steps` was logged."""
    x_col = _column(runs, "sim_steps", "epoch")
    return x_col, "simulation steps" if x_col == "sim_steps" else "epoch"


def _order(keys):
    def rank(k):
        algo, variant = k
        return (algo, VARIANT_ORDER.index(variant) if variant in VARIANT_ORDER else 99, variant)

    return sorted(keys, key=rank)


def _seed_rank(seed: Any) -> tuple:
    """Integer seeds first and in order, then anything else ('?', None) by its text."""
    return (0, seed, "") if isinstance(seed, int) else (1, 0, str(seed))


def _lane_changes_per_lap(m: dict) -> float:
    """Accepted lane-change commands per completed lap (NaN without laps or a `commands` count)."""
    accepted, laps = m.get("commands", {}).get("accepted"), m.get("laps_completed") or 0
    return accepted / laps if accepted is not None and laps else math.nan


def _time_cost_ratios(evals: list[dict]) -> bool:
    """Set each evaluation's `time_ratio`: its time cost over the mean time cost of the rule-based reference's
    evaluations on the same scenario with the same laps (NaN without one). False when no `rule` evaluation is
    among the inputs (then the tables have no ratio column)."""
    ref: dict[tuple, list[float]] = defaultdict(list)
    for e in evals:
        if e["key"] == ("baseline", "rule"):
            ref[(e["scenario"], e["metrics"]["laps_completed"])].append(e["metrics"]["time_cost_s"])
    for e in evals:
        costs = ref.get((e["scenario"], e["metrics"]["laps_completed"]))
        e["time_ratio"] = e["metrics"]["time_cost_s"] / float(np.mean(costs)) if costs else math.nan
    return bool(ref)


def _test_columns(eval_rules: list[str], with_ratio: bool) -> list[tuple[str, Any, str]]:
    """(header, value of an evaluation, format) of the test tables' metric columns; the first len(eval_rules) + 2
    are the panels of the test figures."""
    cols: list[tuple[str, Any, str]] = [
        (f"{r} compliance", lambda e, r=r: e["metrics"]["rule_compliance"].get(r, math.nan), "{:.3f}")
        for r in eval_rules]
    cols += [("emergency brakes / lap", lambda e: e["metrics"]["emergency_brake_rate"], "{:.2f}"),
             ("time cost [s]", lambda e: e["metrics"]["time_cost_s"], "{:.0f}")]
    if with_ratio:
        cols.append(("time cost / rule-based's", lambda e: e["time_ratio"], "{:.2f}"))
    cols.append(("accepted lane changes / lap", lambda e: _lane_changes_per_lap(e["metrics"]), "{:.1f}"))
    return cols


def _algo_axes(plt: Any, algos: list[str]) -> tuple[Any, Any]:
    fig, axes = plt.subplots(1, len(algos), figsize=(6 * len(algos), 4), squeeze=False)
    return fig, axes[0]


def _save(fig: Any, path: Path, plt: Any, dpi: int = 120) -> str:
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path.name


def _plot_training(groups: dict[tuple[str, str], list[dict]], rules: list[str], out: Path, plt: Any) -> list[str]:
    """training_return.png, training_return_wall.png (when every run logged `wall_s`), training_rules.png."""
    runs = [r for rs in groups.values() for r in rs]
    algos = sorted({k[0] for k in groups})
    written = []
    # the env's undiscounted per-step reward: tprl's learner sees a discounted period sum and tprl-mean a
    # period mean, so the learner's own reward is not comparable across variants
    ret_col = _column(runs, "step_reward_per_ksim", "reward_per_ksim")
    ret_label = ("per-step reward per 1000 sim steps" if ret_col == "step_reward_per_ksim"
                 else "learner reward per 1000 sim steps")
    x_col, x_label = _x_axis(runs)

    fig, axes = _algo_axes(plt, algos)
    for ax, algo in zip(axes, algos):
        for key in _order([k for k in groups if k[0] == algo]):
            x, mean, std = _curve(groups[key], ret_col, x_col)
            ax.plot(x, mean, label=f"{key[1]} (n={len(groups[key])})")
            ax.fill_between(x, mean - std, mean + std, alpha=0.2)
        ax.set_title(f"{algo.upper()}: training reward (mean ± std over seeds)")
        ax.set_xlabel(x_label)
        ax.set_ylabel(ret_label)
        ax.legend(fontsize=8)
        ax.grid(alpha=0.3)
    written.append(_save(fig, out / "training_return.png", plt))

    if _column(runs, "wall_s", "") == "wall_s":  # runs differ in time: one line per run, a colour per variant
        fig, axes = _algo_axes(plt, algos)
        for ax, algo in zip(axes, algos):
            for i, key in enumerate(_order([k for k in groups if k[0] == algo])):
                for j, r in enumerate(sorted(groups[key], key=lambda r: _seed_rank(r["seed"]))):
                    ax.plot([_num(row.get("wall_s")) / 60 for row in r["rows"]],
                            [_num(row.get(ret_col)) for row in r["rows"]], color=f"C{i}", lw=1,
                            label=f"{key[1]} (n={len(groups[key])})" if j == 0 else None)
            ax.set_title(f"{algo.upper()}: training reward against wall time (one line per run)")
            ax.set_xlabel("wall time [min]")
            ax.set_ylabel(ret_label)
            ax.legend(fontsize=8)
            ax.grid(alpha=0.3)
        written.append(_save(fig, out / "training_return_wall.png", plt))

    if rules:
        fig, axes = plt.subplots(len(rules), len(algos), figsize=(6 * len(algos), 3.2 * len(rules)),
                                 squeeze=False)
        for i, rule in enumerate(rules):
            for j, algo in enumerate(algos):
                ax = axes[i][j]
                rule_col = _column(runs, f"ksim_{rule}", f"ep_{rule}")
                for key in _order([k for k in groups if k[0] == algo]):
                    x, mean, std = _curve(groups[key], rule_col, x_col)
                    ok = ~np.isnan(mean)
                    ax.plot(x[ok], mean[ok], marker=".", label=key[1])
                    ax.fill_between(x[ok], (mean - std)[ok], (mean + std)[ok], alpha=0.2)
                ax.set_title(f"{algo.upper()}: {rule} reward " + (
                    "per 1000 sim steps" if rule_col.startswith("ksim_") else "per episode"))
                ax.set_xlabel(x_label)
                ax.grid(alpha=0.3)
                ax.legend(fontsize=8)
        written.append(_save(fig, out / "training_rules.png", plt))
    return written


def report(paths: list[str | Path], out_dir: str | Path) -> dict[str, Any]:
    """Write the figures and results.md; returns what was found and written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dirs, eval_dirs = find_inputs(paths)
    runs = [_read_run(d) for d in run_dirs]
    evals = [_read_eval(d) for d in eval_dirs]
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written: list[str] = []

    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in runs:
        groups[(r["algo"], r["variant"])].append(r)
    rules = sorted({x for r in runs for x in r["rules"]})
    if groups:
        written += _plot_training(groups, rules, out, plt)

    egroups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for e in evals:
        egroups[e["key"]].append(e)
    learned = _order([k for k in egroups if k[0] != "baseline"])
    baselines = {k[1]: egroups[k] for k in egroups if k[0] == "baseline"}
    eval_rules = sorted({r for e in evals for r in e["metrics"].get("rule_compliance", {})})
    columns = _test_columns(eval_rules, _time_cost_ratios(evals))
    panels = columns[:len(eval_rules) + 2]  # compliance per rule, emergency brakes, time cost
    greedy = [k for k in learned if not k[0].endswith(" sampled")]
    sampled = [k for k in learned if k[0].endswith(" sampled")]
    figures = [("test_metrics.png", greedy, "greedy commands")]
    if sampled:
        figures.append(("test_metrics_sampled.png", sampled, "commands sampled from the policy"))
    for fname, shown, what in figures if (learned or baselines) else []:
        fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4), squeeze=False)
        labels = [f"{a.replace(' sampled', '')}\n{v}" for a, v in shown]
        for ax, (title, fn, _) in zip(axes[0], panels):
            data = [[fn(e) for e in egroups[k]] for k in shown]
            if data:
                ax.boxplot(data, tick_labels=labels) if _has_tick_labels() else ax.boxplot(data, labels=labels)
                for x, vals in enumerate(data, start=1):
                    ax.scatter(np.full(len(vals), x), vals, s=12, color="k", zorder=3)
            for name, style in (("rule", "--"), ("keep", ":"), ("sumo", "-.")):
                if name in baselines:
                    v = float(np.mean([fn(e) for e in baselines[name]]))
                    ax.axhline(v, linestyle=style, color="tab:red" if name == "rule" else "tab:gray",
                               label=f"{name} policy")
            ax.set_title(title)
            ax.grid(alpha=0.3)
            ax.tick_params(axis="x", labelsize=7)
            if baselines:
                ax.legend(fontsize=7)
        fig.suptitle(f"test results on the crossroad ({what})")
        written.append(_save(fig, out / fname, plt))

    shown_robustness = _plot_robustness(evals, out / "robustness.png", plt)
    if shown_robustness is not None:
        written.append("robustness.png")

    erows = [(k, egroups[k]) for k in learned] + [(("baseline", n), v) for n, v in sorted(baselines.items())]
    table = _table(groups, erows, columns, rules)
    if shown_robustness is not None:
        table += f"\nrobustness.png: each rule's robustness over time in {shown_robustness}\n"
    (out / "results.md").write_text(table)
    written.append("results.md")
    return {"runs": len(runs), "evaluations": len(evals), "written": [str(out / w) for w in written]}


def _plot_robustness(evals: list[dict], path: Path, plt: Any) -> str | None:
    """Each rule's robustness over simulated time in the first evaluation whose trace.csv has it (a learned
    policy's before a baseline's), one panel per rule (own units) and one line per ego; returns that evaluation's
    directory (None: no trace has robustness)."""
    for e in sorted(evals, key=lambda e: e["key"][0] == "baseline"):  # stable: learned first, in input order
        trace = EpisodeDir(e["dir"]).trace
        if not trace.is_file():
            continue
        rows = read_csv_rows(trace)
        rules = [c[len("robustness_"):] for c in (rows[0] if rows else {}) if c.startswith("robustness_")]
        if not rules:
            continue
        fig, axes = plt.subplots(len(rules), 1, figsize=(9, 1.8 * len(rules) + 0.6), sharex=True, squeeze=False)
        egos = sorted({r["ego"] for r in rows})
        for ax, rule in zip(axes[:, 0], rules):
            for ego in egos:
                pts = [(float(r["time"]), float(r[f"robustness_{rule}"])) for r in rows
                       if r["ego"] == ego and r[f"robustness_{rule}"] != ""]
                if pts:
                    t, v = zip(*pts)
                    ax.plot(t, v, lw=0.8, label=ego)
            ax.axhline(0.0, color="k", lw=0.6)
            ax.set_ylabel(rule, fontsize=8)
            ax.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=7, loc="upper right")
        axes[-1, 0].set_xlabel("simulated time [s]")
        fig.suptitle(f"rule robustness (> 0 holds, < 0 violated): {e['dir'].name}")
        fig.tight_layout()
        fig.savefig(path, dpi=110)
        plt.close(fig)
        return str(e["dir"])
    return None


def _has_tick_labels() -> bool:
    import matplotlib

    major, minor = (int(x) for x in matplotlib.__version__.split(".")[:2])
    return (major, minor) >= (3, 9)


def _ms(vals: list[float], fmt: str = "{:.3f}") -> str:
    vals = [v for v in vals if not math.isnan(v)]
    if not vals:
        return "–"
    if len(vals) == 1:
        return fmt.format(vals[0])
    return f"{fmt.format(float(np.mean(vals)))} ± {fmt.format(float(np.std(vals)))}"


def _fmt(v: float, fmt: str) -> str:
    return "–" if math.isnan(v) else fmt.format(v)


def _row(cells: list[str]) -> str:
    return "| " + " | ".join(cells) + " |"


def _head(cells: list[str]) -> list[str]:
    return [_row(cells), "|" + "---|" * len(cells)]


def _table(groups, erows, columns, rules) -> str:
    lines = ["# Results", ""]
    if groups:
        lines += ["## Training (last epoch, mean ± std over seeds)", ""]
        lines += _head(["algorithm", "variant", "seeds", "epochs", "per-step reward / 1000 sim steps",
                        "learner reward / 1000 sim steps"] + [f"{r} / 1000 sim steps" for r in rules] + [
                        "exploration: PPO entropy (max ln 3 = 1.10) / DDQN epsilon"])
        for key in _order(list(groups)):
            rs = groups[key]
            last = [r["rows"][-1] for r in rs if r["rows"]]
            cells = [key[0], key[1], str(len(rs)), str(max(len(r["rows"]) for r in rs)),
                     _ms([_num(x.get("step_reward_per_ksim")) for x in last], "{:.2f}"),
                     _ms([_num(x.get("reward_per_ksim")) for x in last], "{:.2f}")]
            cells += [_ms([_num(x.get(f"ksim_{r}")) for x in last], "{:.2f}") for r in rules]
            cells.append(_ms([_num(x.get("entropy" if key[0] == "ppo" else "epsilon")) for x in last], "{:.2f}"))
            lines.append(_row(cells))
        runs = [r for rs in groups.values() for r in rs]
        x_axis = ("against simulation steps" if _x_axis(runs)[0] == "sim_steps"
                  else "per epoch (a run without sim_steps)")
        wall = ("training_return_wall.png: against wall time" if _column(runs, "wall_s", "") == "wall_s"
                else "no training_return_wall.png (a run without wall_s)")
        lines += ["", f"training_return.png, training_rules.png: {x_axis}; {wall}"]
        lines += ["", "## Training wall time (per run; processes: the trainer and its worker processes, from "
                  "summary.json)", ""]
        lines += _head(["algorithm", "variant", "seed", "epochs", "simulation steps", "wall time [min]",
                        "processes", "run"])
        for key in _order(list(groups)):
            for r in sorted(groups[key], key=lambda r: (_seed_rank(r["seed"]), r["dir"].name, r["dir"])):
                last = r["rows"][-1] if r["rows"] else {}
                lines.append(_row([key[0], key[1], str(r["seed"]), str(len(r["rows"])),
                                   _fmt(_num(last.get("sim_steps")), "{:.0f}"),
                                   _fmt(_num(last.get("wall_s")) / 60, "{:.1f}"),
                                   str(r["summary"].get("processes", "–")), r["dir"].name]))
        lines.append("")
    if erows:
        def who(key):  # policy and variant cells
            return [key[1], "–"] if key[0] == "baseline" else [key[0], key[1]]

        lines += ["## Test on the crossroad (mean ± std over seeds; min in brackets)", ""]
        lines += _head(["policy", "variant", "seeds"] + [c[0] for c in columns] + ["collisions", "laps"])
        for key, es in erows:
            cells = who(key) + [str(len(es))]
            for header, fn, fmt in columns:
                vals = [fn(e) for e in es]
                cells.append(_ms(vals, fmt) + (f" ({min(vals):.3f})" if header.endswith(" compliance") else ""))
            cells += [str(sum(e["metrics"]["collisions"] for e in es)),
                      _ms([float(e["metrics"]["laps_completed"]) for e in es], "{:.1f}")]
            lines.append(_row(cells))
        lines += ["", "## Test on the crossroad, per evaluation", ""]
        lines += _head(["policy", "variant", "seed"] + [c[0] for c in columns] + ["collisions", "laps",
                                                                                 "evaluation"])
        for key, es in erows:
            for e in sorted(es, key=lambda e: (_seed_rank(e["seed"]), e["metrics"]["laps_completed"],
                                               e["dir"].name, e["dir"])):
                cells = who(key) + ["–" if e["seed"] is None else str(e["seed"])]
                cells += [_fmt(_num(fn(e)), fmt) for _, fn, fmt in columns]
                cells += [str(e["metrics"]["collisions"]), str(e["metrics"]["laps_completed"]), e["dir"].name]
                lines.append(_row(cells))
        lines.append("")
    return "\n".join(lines) + "\n"

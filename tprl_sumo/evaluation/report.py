"""`tprl report`: the paper's figures and a markdown table from training runs and evaluations.

Inputs are directories: training runs (metrics.csv + config.toml), evaluations (metrics.json + eval.json), or
folders that contain them (searched recursively). Outputs in DIR:

- training_return.png: mean +- std over seeds of the training reward per algorithm and variant, per epoch
  (the paper's "overall reward mean"; we plot reward per 1000 simulation steps, defined for every epoch, since
  an epoch may end before an episode does);
- training_rules.png: the same for each rule's reward (the paper's R1 and R2 curves);
- test_metrics.png: box plots across seeds per variant of the test metrics (compliance per rule, emergency-brake
  rate, time cost), with the rule-based policy as a reference line;
- robustness.png: each rule's robustness over time in one evaluation (the first whose trace.csv has it);
- results.md: the table of all of it.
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
    except (OSError, ValueError) as exc:
        raise UserError(f"{d}: cannot read the run ({exc})") from None
    algo = cfg.get("run", {}).get("algo", "?")
    variant = cfg.get("env", {}).get("variant", "?")
    seed = cfg.get("run", {}).get("seed", "?")
    rules = [c[3:] for c in (rows[0].keys() if rows else []) if c.startswith("ep_") and c not in ("ep_return",
                                                                                                  "ep_len_sim")]
    return {"dir": d, "algo": algo, "variant": variant, "seed": seed, "rows": rows, "rules": rules}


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
    return {"dir": d, "key": key, "seed": pol.get("seed"), "metrics": metrics}


def _num(v: Any) -> float:
    try:
        x = float(v)
    except (TypeError, ValueError):
        return math.nan
    return x


def _curve(runs: list[dict], column: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(epochs, mean, std) over runs of a metrics column (NaN where a run lacks the value)."""
    n = max(len(r["rows"]) for r in runs)
    data = np.full((len(runs), n), np.nan)
    for i, r in enumerate(runs):
        for j, row in enumerate(r["rows"]):
            data[i, j] = _num(row.get(column))
    with np.errstate(all="ignore"):
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mean = np.nanmean(data, axis=0)
            std = np.nanstd(data, axis=0)
    return np.arange(1, n + 1), mean, std


def _column(runs: list[dict], new: str, old: str) -> str:
    """`new` when every run logged it, else `old` (runs from before the column existed)."""
    return new if runs and all(r["rows"] and new in r["rows"][0] for r in runs) else old


def _order(keys):
    def rank(k):
        algo, variant = k
        return (algo, VARIANT_ORDER.index(variant) if variant in VARIANT_ORDER else 99, variant)

    return sorted(keys, key=rank)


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
    algos = sorted({k[0] for k in groups})
    rules = sorted({x for r in runs for x in r["rules"]})

    if groups:
        # the env's undiscounted per-step reward: tprl's learner sees a discounted period sum and tprl-mean a
        # period mean, so the learner's own reward is not comparable across variants
        ret_col = _column(runs, "step_reward_per_ksim", "reward_per_ksim")
        fig, axes = plt.subplots(1, len(algos), figsize=(6 * len(algos), 4), squeeze=False)
        for ax, algo in zip(axes[0], algos):
            for key in _order([k for k in groups if k[0] == algo]):
                ep, mean, std = _curve(groups[key], ret_col)
                ax.plot(ep, mean, label=f"{key[1]} (n={len(groups[key])})")
                ax.fill_between(ep, mean - std, mean + std, alpha=0.2)
            ax.set_title(f"{algo.upper()}: training reward (mean ± std over seeds)")
            ax.set_xlabel("epoch")
            ax.set_ylabel("per-step reward per 1000 sim steps" if ret_col == "step_reward_per_ksim"
                          else "learner reward per 1000 sim steps")
            ax.legend(fontsize=8)
            ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / "training_return.png", dpi=120)
        plt.close(fig)
        written.append("training_return.png")

        if rules:
            fig, axes = plt.subplots(len(rules), len(algos), figsize=(6 * len(algos), 3.2 * len(rules)),
                                     squeeze=False)
            for i, rule in enumerate(rules):
                for j, algo in enumerate(algos):
                    ax = axes[i][j]
                    rule_col = _column(runs, f"ksim_{rule}", f"ep_{rule}")
                    for key in _order([k for k in groups if k[0] == algo]):
                        ep, mean, std = _curve(groups[key], rule_col)
                        ok = ~np.isnan(mean)
                        ax.plot(ep[ok], mean[ok], marker=".", label=key[1])
                        ax.fill_between(ep[ok], (mean - std)[ok], (mean + std)[ok], alpha=0.2)
                    ax.set_title(f"{algo.upper()}: {rule} reward " + (
                        "per 1000 sim steps" if rule_col.startswith("ksim_") else "per episode"))
                    ax.set_xlabel("epoch")
                    ax.grid(alpha=0.3)
                    ax.legend(fontsize=8)
            fig.tight_layout()
            fig.savefig(out / "training_rules.png", dpi=120)
            plt.close(fig)
            written.append("training_rules.png")

    egroups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for e in evals:
        egroups[e["key"]].append(e)
    learned = _order([k for k in egroups if k[0] != "baseline"])
    baselines = {k[1]: egroups[k] for k in egroups if k[0] == "baseline"}
    eval_rules = sorted({r for e in evals for r in e["metrics"].get("rule_compliance", {})})
    panels = [(f"{r} compliance", lambda m, r=r: m["rule_compliance"].get(r, math.nan)) for r in eval_rules]
    panels += [("emergency brakes per lap", lambda m: m["emergency_brake_rate"]),
               ("time cost [s]", lambda m: m["time_cost_s"])]
    greedy = [k for k in learned if not k[0].endswith(" sampled")]
    sampled = [k for k in learned if k[0].endswith(" sampled")]
    figures = [("test_metrics.png", greedy, "greedy commands")]
    if sampled:
        figures.append(("test_metrics_sampled.png", sampled, "commands sampled from the policy"))
    for fname, shown, what in figures if (learned or baselines) else []:
        fig, axes = plt.subplots(1, len(panels), figsize=(4.2 * len(panels), 4), squeeze=False)
        labels = [f"{a.replace(' sampled', '')}\n{v}" for a, v in shown]
        for ax, (title, fn) in zip(axes[0], panels):
            data = [[fn(e["metrics"]) for e in egroups[k]] for k in shown]
            if data:
                ax.boxplot(data, tick_labels=labels) if _has_tick_labels() else ax.boxplot(data, labels=labels)
                for x, vals in enumerate(data, start=1):
                    ax.scatter(np.full(len(vals), x), vals, s=12, color="k", zorder=3)
            for name, style in (("rule", "--"), ("keep", ":"), ("sumo", "-.")):
                if name in baselines:
                    v = float(np.mean([fn(e["metrics"]) for e in baselines[name]]))
                    ax.axhline(v, linestyle=style, color="tab:red" if name == "rule" else "tab:gray",
                               label=f"{name} policy")
            ax.set_title(title)
            ax.grid(alpha=0.3)
            ax.tick_params(axis="x", labelsize=7)
            if baselines:
                ax.legend(fontsize=7)
        fig.suptitle(f"test results on the crossroad ({what})")
        fig.tight_layout()
        fig.savefig(out / fname, dpi=120)
        plt.close(fig)
        written.append(fname)

    shown_robustness = _plot_robustness(evals, out / "robustness.png", plt)
    if shown_robustness is not None:
        written.append("robustness.png")

    table = _table(groups, egroups, learned, baselines, eval_rules, rules)
    if shown_robustness is not None:
        table += f"\nrobustness.png: each rule's robustness over time in {shown_robustness}\n"
    (out / "results.md").write_text(table)
    written.append("results.md")
    return {"runs": len(runs), "evaluations": len(evals), "written": [str(out / w) for w in written]}


def _plot_robustness(evals: list[dict], path: Path, plt: Any) -> str | None:
    """Each rule's robustness over simulated time in the first evaluation whose trace.csv has it, one panel per
    rule (own units) and one line per ego; returns that evaluation's directory (None: no trace has robustness)."""
    for e in evals:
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


def _table(groups, egroups, learned, baselines, eval_rules, rules) -> str:
    lines = ["# Results", ""]
    if groups:
        lines += ["## Training (last epoch, mean ± std over seeds)", ""]
        head = ["algorithm", "variant", "seeds", "epochs", "per-step reward / 1000 sim steps",
                "learner reward / 1000 sim steps"] + [f"{r} / 1000 sim steps" for r in rules] + [
                "exploration: PPO entropy (max ln 3 = 1.10) / DDQN epsilon"]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for key in _order(list(groups)):
            rs = groups[key]
            last = [r["rows"][-1] for r in rs if r["rows"]]
            cells = [key[0], key[1], str(len(rs)), str(max(len(r["rows"]) for r in rs)),
                     _ms([_num(x.get("step_reward_per_ksim")) for x in last], "{:.2f}"),
                     _ms([_num(x.get("reward_per_ksim")) for x in last], "{:.2f}")]
            cells += [_ms([_num(x.get(f"ksim_{r}")) for x in last], "{:.2f}") for r in rules]
            cells.append(_ms([_num(x.get("entropy" if key[0] == "ppo" else "epsilon")) for x in last], "{:.2f}"))
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    if egroups:
        lines += ["## Test on the crossroad (mean ± std over seeds; min in brackets)", ""]
        head = ["policy", "variant", "seeds"] + [f"{r} compliance" for r in eval_rules] + [
            "emergency brakes / lap", "time cost [s]", "collisions", "laps"]
        lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        rows = [(k, egroups[k]) for k in learned] + [(("baseline", n), v) for n, v in sorted(baselines.items())]
        for key, es in rows:
            ms = [e["metrics"] for e in es]
            cells = [key[0] if key[0] != "baseline" else key[1], key[1] if key[0] != "baseline" else "–", str(len(es))]
            for r in eval_rules:
                vals = [m["rule_compliance"].get(r, math.nan) for m in ms]
                cells.append(f"{_ms(vals)} ({min(vals):.3f})")
            cells += [_ms([m["emergency_brake_rate"] for m in ms], "{:.2f}"),
                      _ms([m["time_cost_s"] for m in ms], "{:.0f}"),
                      str(sum(m["collisions"] for m in ms)),
                      _ms([float(m["laps_completed"]) for m in ms], "{:.1f}")]
            lines.append("| " + " | ".join(cells) + " |")
        lines.append("")
    return "\n".join(lines) + "\n"

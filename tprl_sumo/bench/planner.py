"""`tprl bench planner`: hybrid A* on seeded random lane-change situations, judged by `planning.oracle`.

Times every plan and reports the success rate where the oracle's brute-force witness proves that a free lane
change exists, the refusals of blocked-by-construction cases and the number of returned plans that fail the
oracle's independent trajectory check (must be 0). Refusals proven before the search (`PlanResult.refuted_by`)
are checked twice: against the witness (`proofs_on_witness_feasible`) and by running the search itself without
the proof (`proofs_contradicted`); both must be 0.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from tprl_sumo.planning import oracle
from tprl_sumo.planning.hybrid_astar import HybridAStar, PlannerConfig
from tprl_sumo.planning.road import Corridor
from tprl_sumo.planning.vehicle import VehicleParams

__all__ = ["bench_planner"]


def bench_planner(n: int = 200, seed: int = 0, config: PlannerConfig | None = None,
                  params: VehicleParams | None = None, witness: bool = True,
                  corridors: dict[str, Corridor] | None = None, check_proofs: bool = True) -> dict:
    """Time the planner on `n` seeded random lane-change situations.

    Geometries (cycled): by default synthetic ones — a straight two-lane road, the oval's curve (road-centre
    radius 2.5 m) and 90 deg junction-like turns (road-centre radius 1.2 m, left and right); with `corridors`
    (name -> Corridor, e.g. the real maps' routes) situations anywhere along those routes instead. Ego speed
    U[0.2, 0.6] m/s, desired speed 0.556 m/s; a slow leader (0.15-0.35 m/s) in the ego lane at a random
    admissible gap (75 %); 0-3 vehicles in the target lane at random offsets (-4..6 m) and speeds (0.15-0.7
    m/s), or (15 %) a platoon alongside at the ego's speed, reaching far enough back that even crawling at
    min_speed lets no gap reach the ego within the horizon (the change is impossible). Plans get `s_hint`, as
    the integrator's will.

    A case counts as feasible when `oracle.witness` finds a free path (a brute-force family of delayed quintic lane
    changes under eight speed profiles, checked with shapely and stricter than the planner); `success_rate` is
    the planner's ok rate over those. Blocked-by-construction cases should be refused (`refused_infeasible`).
    Every ok trajectory is validated with `oracle.validate_trajectory` (`invalid_ok` must be 0). Timings cover every
    plan (wall clock inside `plan`, so they include building the obstacle table). With `check_proofs`, every
    refusal proven before the search is planned again with `prove_refusals=False` (untimed): the search must not
    find a plan either (`proofs_contradicted`).
    """
    cfg = config if config is not None else PlannerConfig()
    p = params if params is not None else VehicleParams()
    rng = np.random.default_rng(seed)
    if corridors:
        kinds: tuple[str, ...] = tuple(corridors)
        cors: dict[str, Corridor] = dict(corridors)
    else:
        kinds = ("straight", "oval", "turn_left", "straight", "oval", "turn_right")
        cors = {}
    planners: dict[str, HybridAStar] = {}
    searchers: dict[str, HybridAStar] = {}  # the same without the proof, to cross-check its refusals
    rows = []
    for i in range(n):
        kind = kinds[i % len(kinds)]
        case = oracle.make_case(rng, kind, p, cfg, cors.get(kind))
        if kind not in planners:
            cors.setdefault(kind, Corridor(case["frame"], 0.5, 2))
            planners[kind] = HybridAStar(cors[kind], p, cfg)
            planners[kind].plan(case["start"], 0.0, case["target"], [], None, 0.556, case["s_hint"])  # warm-up
        res = planners[kind].plan(case["start"], 0.0, case["target"], case["obstacles"], case["leader_speed"],
                                  case["v_des"], case["s_hint"])
        corridors_k = cors[kind]
        feasible = oracle.witness(case, corridors_k, p, cfg) if witness else None
        contradicted = None
        if res.refuted_by and check_proofs:
            if kind not in searchers:
                searchers[kind] = HybridAStar(cors[kind], p, replace(cfg, prove_refusals=False))
            again = searchers[kind].plan(case["start"], 0.0, case["target"], case["obstacles"],
                                         case["leader_speed"], case["v_des"], case["s_hint"])
            contradicted = again.ok
        invalid = []
        if res.ok:
            invalid = oracle.validate_trajectory(res.trajectory, corridors_k, case["obstacles"], p)
        rows.append({"kind": kind, "ok": res.ok, "reason": res.reason, "ms": res.plan_ms,
                     "expansions": res.expansions, "work": res.work, "feasible": feasible, "blocked": case["blocked"],
                     "invalid": invalid, "refuted_by": res.refuted_by, "contradicted": contradicted,
                     "duration": res.trajectory.duration if res.ok else None,
                     "length": float(np.sum(np.hypot(np.diff(res.trajectory.x), np.diff(res.trajectory.y))))
                     if res.ok else None})
    ms = np.array([r["ms"] for r in rows])
    feas = [r for r in rows if r["feasible"]]
    blocked = [r for r in rows if r["blocked"]]
    unknown = [r for r in rows if not r["feasible"] and not r["blocked"]]
    reasons: dict[str, int] = {}
    for r in rows:
        reasons[r["reason"]] = reasons.get(r["reason"], 0) + 1
    ok_rows = [r for r in rows if r["ok"]]
    refused = [r for r in rows if not r["ok"]]
    proven = [r for r in refused if r["refuted_by"]]
    searched = [r for r in refused if not r["refuted_by"]]
    proofs: dict[str, int] = {}
    for r in proven:
        proofs[r["refuted_by"]] = proofs.get(r["refuted_by"], 0) + 1

    def stat(sel: list[dict], key: str, f) -> float | None:
        return float(f([r[key] for r in sel])) if sel else None

    by_kind = {}
    for kind in sorted({r["kind"] for r in rows}):
        ks = [r for r in rows if r["kind"] == kind]
        kf = [r for r in ks if r["feasible"]]
        by_kind[kind] = {"n": len(ks), "median_ms": float(np.median([r["ms"] for r in ks])),
                         "n_feasible": len(kf),
                         "success_rate": (sum(r["ok"] for r in kf) / len(kf)) if kf else None}
    return {
        "median_ms": float(np.median(ms)),
        "p95_ms": float(np.percentile(ms, 95)),
        "max_ms": float(ms.max()),
        "mean_ms": float(ms.mean()),
        "success_rate": (sum(r["ok"] for r in feas) / len(feas)) if feas else None,
        "n": n,
        "n_feasible": len(feas),
        "n_blocked": len(blocked),
        "refused_infeasible": sum(not r["ok"] for r in blocked),
        "ok_in_blocked": sum(r["ok"] for r in blocked),
        "n_unknown": len(unknown),
        "ok_in_unknown": sum(r["ok"] for r in unknown),
        "invalid_ok": sum(bool(r["invalid"]) for r in rows),
        "feasible_median_ms": float(np.median([r["ms"] for r in feas])) if feas else None,
        "feasible_p95_ms": float(np.percentile([r["ms"] for r in feas], 95)) if feas else None,
        "median_expansions": float(np.median([r["expansions"] for r in rows])),
        "median_work": float(np.median([r["work"] for r in rows])),
        "p95_work": float(np.percentile([r["work"] for r in rows], 95)),
        "max_work": int(max(r["work"] for r in rows)),
        "us_per_work_sample": float(1e3 * sum(r["ms"] for r in searched + ok_rows) /
                                    max(sum(r["work"] for r in rows), 1)),
        "median_work_ok": stat(ok_rows, "work", np.median),
        "n_refused": len(refused),
        "refused_by_proof": len(proven),
        "proofs": proofs,
        "blocked_refused_by_proof": sum(bool(r["refuted_by"]) for r in blocked),
        "proof_refusal_median_ms": stat(proven, "ms", np.median),
        "proof_refusal_max_ms": stat(proven, "ms", np.max),
        "search_refusal_median_ms": stat(searched, "ms", np.median),
        "search_refusal_max_ms": stat(searched, "ms", np.max),
        "search_refusal_median_work": stat(searched, "work", np.median),
        "proofs_on_witness_feasible": sum(bool(r["feasible"]) for r in proven),
        "proofs_contradicted": sum(bool(r["contradicted"]) for r in proven) if check_proofs else None,
        "median_duration_s": float(np.median([r["duration"] for r in ok_rows])) if ok_rows else None,
        "median_path_m": float(np.median([r["length"] for r in ok_rows])) if ok_rows else None,
        "reasons": reasons,
        "by_kind": by_kind,
        "time_budget_ms": cfg.time_budget_ms,
        "work_budget": cfg.work_budget,
        "seed": seed,
    }

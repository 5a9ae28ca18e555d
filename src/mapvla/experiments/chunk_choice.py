"""How good is the ensemble's choice? Held-out demonstrations replayed open loop through the full method.

MAP-VLA's last step blends the base chunk and the prompted chunk by which of them is nearer to the retrieved
demonstration's actions. Whether that choice can add anything over the prompted chunk alone is a question
about the reference: it helps only if "nearer to the reference" tends to mean "nearer to what should be done".
On a demonstration the memory does not hold, what should be done is known: the demonstrator's next ``H``
actions. :func:`replay_choices` feeds each held-out episode's own states and images, at the evaluation's
replanning cadence, to a :class:`~mapvla.online.augmented.MemoryAugmentedPolicy` in ``mapvla`` mode (real
retrieval, stage tracking, prompts and noise) and records, per query, the squared error to the demonstrator of
the base chunk, the prompted chunk, the blended output, the reference itself and the better of the two chunks
(the oracle choice, the most any choice between them can give). :func:`summarize_choices` turns that into
errors relative to the base (95% bootstrap over episodes: the queries of one episode are not independent),
how often the ensemble leans the oracle's way, and both by retrieval distance.

Open loop is not closed loop: the states are the demonstrator's, not the policy's own drift. The replay says
what the choice can do where the memory's reference is as relevant as it will ever be.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from mapvla.eval.stats import cluster_bootstrap
from mapvla.online.ensemble import chunk_sq_distance
from mapvla.shared.errors import InputError


def _sq_dist(a, b) -> float:
    return float(chunk_sq_distance(a, b))


#: the chunk sources scored against the demonstrator's actions, in table order
SOURCES = ("base", "prompted", "blend", "oracle", "reference", "consensus")
#: other choices between the same two chunks, scored from the recorded errors and distances (a blend's error
#: follows from the two chunks' errors and their distance to each other, see :func:`_blend_error`)
DERIVED = ("hard", "blend_consensus", "hard_consensus")
#: how many demonstrations the consensus reference averages (their nearest windows, one per demonstration)
CONSENSUS_DEMOS = 5
SOURCE_NAMES = {
    "base": "base chunk",
    "prompted": "prompted chunk (stage prompt)",
    "blend": "MAP-VLA output (blend)",
    "oracle": "better of the two chunks (oracle choice)",
    "reference": "retrieved reference actions",
    "consensus": f"consensus reference (mean of the {CONSENSUS_DEMOS} nearest demos' actions)",
    "hard": "the chunk nearer the reference, unblended",
    "blend_consensus": "blend, alpha from the consensus reference",
    "hard_consensus": "the chunk nearer the consensus reference, unblended",
}


def _check_heldout(library, episodes) -> None:
    """Refuse an episode whose states are one of the library's demonstrations: its reference would be itself."""
    for ep in episodes:
        for task in library.tasks:
            for i, s in enumerate(task.states):
                if s.shape == ep.states.shape and np.array_equal(s, ep.states):
                    raise InputError(
                        f"episode {ep.episode_index} is demonstration {i} of the library's task {task.key!r}; "
                        "replay held-out episodes (ones the memory does not hold)"
                    )


def replay_choices(
    policy,
    library,
    episodes: Sequence,
    *,
    replan: int = 5,
    temperature: float = 1.0,
    noise: str = "shared",
    prompts: str = "library",
    noise_scale: float = 1.0,
) -> dict:
    """Replay ``episodes`` (with images, not in ``library``) open loop; per-query arrays (see module doc).

    A query every ``replan`` frames, as in evaluation; queries whose ``H`` demonstrator actions run past the
    episode's end are skipped (there is no truth to score them against). The noise of an episode's queries is
    seeded by its episode index, so a replay is reproducible."""
    from mapvla.online.augmented import AugmentConfig, MemoryAugmentedPolicy
    from mapvla.shared.schema import Observation

    if replan < 1:
        raise InputError(f"replan must be >= 1, got {replan}")
    if not episodes:
        raise InputError("no episodes to replay")
    for ep in episodes:
        if ep.images is None:
            raise InputError(f"episode {ep.episode_index}: replay needs its images (load it with images=True)")
        missing = [c for c in policy.config.cameras if c not in ep.images]
        if missing:
            raise InputError(
                f"episode {ep.episode_index}: no {missing} images (the policy reads {policy.config.cameras})"
            )
    _check_heldout(library, episodes)
    agent = MemoryAugmentedPolicy(
        policy,
        library,
        AugmentConfig(mode="mapvla", temperature=temperature, noise=noise, prompts=prompts, noise_scale=noise_scale),
    )
    h = policy.action_horizon
    cols: dict[str, list] = {k: [] for k in ("episode", "task", "frame", "stage", "distance", "alpha")}
    cols.update({f"e_{s}": [] for s in SOURCES})
    cols.update(
        {k: [] for k in ("d_mem", "d_base", "d_mem_arm", "d_base_arm", "d_mem_cons", "d_base_cons", "d_chunks")}
    )
    per_demo: dict[int, list] = {}
    for ep in episodes:
        agent.reset(_identity(library, ep), seed=int(ep.episode_index))
        task_pos = agent.task_pos
        for t in range(len(ep)):
            if t % replan:
                agent.observe(ep.states[t])
                continue
            obs = Observation(
                state=ep.states[t],
                instruction=ep.instruction,
                images={c: ep.images[c][t] for c in policy.config.cameras},
            )
            out = agent.act(obs)
            if t + h > len(ep):
                continue
            truth = ep.actions[t : t + h].astype(np.float64)
            ch = agent.last_chunks
            base, prompted, ref = (np.asarray(ch[k], dtype=np.float64) for k in ("base", "prompted", "reference"))
            err = {
                "base": _sq_dist(base, truth),
                "prompted": _sq_dist(prompted, truth),
                "blend": _sq_dist(out, truth),
                "reference": _sq_dist(ref, truth),
            }
            err["oracle"] = min(err["base"], err["prompted"])
            cons = _consensus(per_demo, library, task_pos, agent, h)
            err["consensus"] = _sq_dist(cons, truth)
            for s in SOURCES:
                cols[f"e_{s}"].append(err[s])
            info = agent.last_info
            cols["episode"].append(int(ep.episode_index))
            cols["task"].append(int(task_pos))
            cols["frame"].append(t)
            cols["stage"].append(int(info["stage"]))
            cols["distance"].append(float(info["distance"]))
            cols["alpha"].append(float(info["alpha"]))
            cols["d_mem"].append(_sq_dist(prompted, ref))
            cols["d_base"].append(_sq_dist(base, ref))
            # the same distances without the gripper column, whose +-1 commands dominate a squared distance
            cols["d_mem_arm"].append(_sq_dist(prompted[:, :-1], ref[:, :-1]))
            cols["d_base_arm"].append(_sq_dist(base[:, :-1], ref[:, :-1]))
            cols["d_mem_cons"].append(_sq_dist(prompted, cons))
            cols["d_base_cons"].append(_sq_dist(base, cons))
            cols["d_chunks"].append(_sq_dist(prompted, base))
    arrays = {k: np.asarray(v) for k, v in cols.items()}
    if len(arrays["frame"]) == 0:
        raise InputError(f"no query of these episodes has {h} actions after it (episodes shorter than the horizon)")
    arrays["task_keys"] = np.asarray([t.key for t in library.tasks])
    return arrays


def _consensus(cache: dict, library, task_pos: int, agent, horizon: int) -> np.ndarray:
    """The mean of the reference chunks of the ``CONSENSUS_DEMOS`` demonstrations whose best window (each
    searched on its own, within one stage of the agent's stage before this query) is nearest the window."""
    from mapvla.online.retrieval import Retriever, pad_window

    if task_pos not in cache:
        t = library.tasks[task_pos]
        cache[task_pos] = [
            Retriever([s], [lab], window=agent.window, features=agent.features, demo_actions=[a])
            for s, a, lab in zip(t.states, t.actions, t.labels, strict=True)
        ]
    win = pad_window(np.stack(agent.history[-agent.window :]), agent.window)
    stage = int(agent.last_info["prev_stage"])
    hits = []
    for k, r in enumerate(cache[task_pos]):
        res = r.query(win, stage)
        hits.append((res.distance, k, res.index))
    hits.sort()  # nearest first; ties by demonstration order
    refs = [cache[task_pos][k].reference_actions(0, j, horizon) for _, k, j in hits[:CONSENSUS_DEMOS]]
    return np.mean(np.asarray(refs, dtype=np.float64), axis=0)


def _identity(library, ep):
    """The library position of an episode's task: by suite/task id when the library has it, else instruction."""
    key = f"{ep.suite}/{ep.task_id}" if ep.suite is not None else None
    keys = [t.key for t in library.tasks]
    return key if key in keys else ep.instruction


def _blend_error(alpha, e_prompted, e_base, d_chunks):
    """Squared error of ``alpha * prompted + (1 - alpha) * base`` from the chunks' own squared errors and their
    squared distance to each other: ``a e_p + (1 - a) e_b - a (1 - a) |p - b|^2`` (exact for squared L2)."""
    a = np.asarray(alpha, dtype=np.float64)
    return a * e_prompted + (1 - a) * e_base - a * (1 - a) * d_chunks


def derived_errors(arrays: dict) -> dict[str, np.ndarray]:
    """Per-query errors of the :data:`DERIVED` choices."""
    from mapvla.online.ensemble import stable_sigmoid

    ep, eb = arrays["e_prompted"], arrays["e_base"]
    alpha_c = stable_sigmoid(np.asarray(arrays["d_base_cons"] - arrays["d_mem_cons"], dtype=np.float64))
    return {
        "hard": np.where(arrays["d_mem"] < arrays["d_base"], ep, eb),
        "blend_consensus": _blend_error(alpha_c, ep, eb, arrays["d_chunks"]),
        "hard_consensus": np.where(arrays["d_mem_cons"] < arrays["d_base_cons"], ep, eb),
    }


def summarize_choices(arrays: dict, *, resamples: int = 2000, seed: int = 0, bins: int = 5) -> dict:
    """Errors relative to the base, the choice's agreement with the oracle, both by retrieval distance
    (``bins`` quantile bins) and per task (JSON-able). Agreement counts the queries whose two chunks differ in
    error; the ensemble leans to the prompted chunk where alpha > 1/2."""
    rng = np.random.default_rng(seed)
    ep = arrays["episode"]
    groups = [np.flatnonzero(ep == e) for e in np.unique(ep)]
    e = {s: arrays[f"e_{s}"] for s in SOURCES}
    e.update(derived_errors(arrays))
    oracle_prompted = e["prompted"] < e["base"]
    decided = e["prompted"] != e["base"]
    lean = arrays["alpha"] > 0.5
    lean_arm = arrays["d_mem_arm"] < arrays["d_base_arm"]
    lean_cons = arrays["d_mem_cons"] < arrays["d_base_cons"]

    def rel(s):
        return lambda idx: float(e[s][idx].mean() / e["base"][idx].mean() - 1)

    def agree(mask_lean):
        def f(idx):
            d = idx[decided[idx]]
            return float(np.mean(mask_lean[d] == oracle_prompted[d])) if len(d) else float("nan")

        return f

    all_idx = np.arange(len(ep))
    out: dict = {
        "episodes": [int(x) for x in np.unique(ep)],
        "queries": int(len(ep)),
        "error": {
            s: {
                "mean": float(e[s].mean()),
                "rel_to_base": rel(s)(all_idx),
                "ci95": cluster_bootstrap(groups, rel(s), resamples, rng) if s != "base" else [0.0, 0.0],
            }
            for s in SOURCES + DERIVED
        },
        "choice": {
            "prompted_better": float(oracle_prompted[decided].mean()),
            "leans_prompted": float(lean.mean()),
            "mean_alpha": float(arrays["alpha"].mean()),
            "agreement": agree(lean)(all_idx),
            "agreement_ci95": cluster_bootstrap(groups, agree(lean), resamples, rng),
            "agreement_arm_only": agree(lean_arm)(all_idx),
            "agreement_arm_only_ci95": cluster_bootstrap(groups, agree(lean_arm), resamples, rng),
            "agreement_consensus": agree(lean_cons)(all_idx),
            "agreement_consensus_ci95": cluster_bootstrap(groups, agree(lean_cons), resamples, rng),
        },
    }
    edges = np.quantile(arrays["distance"], np.linspace(0, 1, bins + 1))
    rows = []
    for k in range(bins):
        lo, hi = edges[k], edges[k + 1]
        idx = np.flatnonzero((arrays["distance"] >= lo) & ((arrays["distance"] < hi) | (k == bins - 1)))
        if len(idx) == 0:
            continue
        rows.append(
            {
                "distance": [float(lo), float(hi)],
                "queries": int(len(idx)),
                "prompted_better": float(oracle_prompted[idx][decided[idx]].mean()) if decided[idx].any() else None,
                "agreement": agree(lean)(idx),
                "rel_prompted": rel("prompted")(idx),
                "rel_blend": rel("blend")(idx),
                "rel_oracle": rel("oracle")(idx),
                "rel_reference": rel("reference")(idx),
            }
        )
    out["by_retrieval_distance"] = rows
    keys = arrays["task_keys"]
    out["per_task"] = {
        str(keys[t]): {
            "queries": int(len(idx)),
            "rel_prompted": rel("prompted")(idx),
            "rel_blend": rel("blend")(idx),
            "rel_oracle": rel("oracle")(idx),
            "agreement": agree(lean)(idx),
        }
        for t in np.unique(arrays["task"])
        if len(idx := np.flatnonzero(arrays["task"] == t))
    }
    return out


def chunk_choice_on_demos(
    policy,
    library,
    episodes: Sequence,
    *,
    replan: int = 5,
    noise: str = "shared",
    prompts: str = "library",
    resamples: int = 2000,
    noise_scale: float = 1.0,
) -> dict:
    """:func:`replay_choices` then :func:`summarize_choices`, with the replay's settings (JSON-able)."""
    arrays = replay_choices(
        policy, library, episodes, replan=replan, noise=noise, prompts=prompts, noise_scale=noise_scale
    )
    summary = summarize_choices(arrays, resamples=resamples)
    settings = {
        "replan": int(replan),
        "horizon": int(policy.action_horizon),
        "noise": noise,
        "prompts": prompts,
        "noise_scale": float(noise_scale),
    }
    return {**settings, **summary}


def _pct(x) -> str:
    return "n/a" if x is None or x != x else f"{100 * x:+.1f}%"


def chunk_choice_markdown(d: dict) -> str:
    """The summary as markdown: the error table and the choice table."""
    c = d["choice"]
    noise = "one noise draw for both passes" if d.get("noise", "shared") == "shared" else "a noise draw per pass"
    if d.get("prompts", "library") != "library":
        noise += f", prompts: {d['prompts']} (a control)"
    if d.get("noise_scale", 1.0) != 1.0:
        noise += f", initial noise scaled by {d['noise_scale']:g}"
    lines = [
        f"Open-loop replay of {len(d['episodes'])} held-out demonstrations, {d['queries']} queries (every "
        f"{d['replan']} frames, chunks of {d['horizon']}, {noise}); squared error to the demonstrator's next actions, "
        "relative to the base chunk, 95% bootstrap over episodes.",
        "",
        "| chunk | mean squared error | vs base [95% CI] |",
        "|---|---|---|",
    ]
    for s in SOURCES + DERIVED:
        if s not in d["error"]:
            continue
        r = d["error"][s]
        ci = "" if s == "base" else f"{_pct(r['rel_to_base'])} [{_pct(r['ci95'][0])}, {_pct(r['ci95'][1])}]"
        lines.append(f"| {SOURCE_NAMES[s]} | {r['mean']:.4f} | {ci} |")
    lines += [
        "",
        f"The prompted chunk is the nearer one to the demonstrator in {100 * c['prompted_better']:.0f}% of queries; "
        f"the ensemble leans to it (alpha > 1/2) in {100 * c['leans_prompted']:.0f}% (mean alpha "
        f"{c['mean_alpha']:.2f}) and agrees with the oracle's choice in {100 * c['agreement']:.1f}% "
        f"[{100 * c['agreement_ci95'][0]:.1f}, {100 * c['agreement_ci95'][1]:.1f}] (50% is a coin); with the "
        f"gripper column left out of its distances, {100 * c['agreement_arm_only']:.1f}% "
        f"[{100 * c['agreement_arm_only_ci95'][0]:.1f}, {100 * c['agreement_arm_only_ci95'][1]:.1f}]; measured "
        f"against the consensus reference, {100 * c['agreement_consensus']:.1f}% "
        f"[{100 * c['agreement_consensus_ci95'][0]:.1f}, {100 * c['agreement_consensus_ci95'][1]:.1f}].",
        "",
        "| retrieval distance | queries | prompted nearer | agreement | prompted vs base | blend vs base "
        "| oracle vs base | reference vs base |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in d["by_retrieval_distance"]:
        pb = "n/a" if r["prompted_better"] is None else f"{100 * r['prompted_better']:.0f}%"
        lines.append(
            f"| {r['distance'][0]:.3f}-{r['distance'][1]:.3f} | {r['queries']} | {pb} | {100 * r['agreement']:.0f}% "
            f"| {_pct(r['rel_prompted'])} | {_pct(r['rel_blend'])} | {_pct(r['rel_oracle'])} "
            f"| {_pct(r['rel_reference'])} |"
        )
    return "\n".join(lines) + "\n"

"""The study's report: Tables 3-4 in the paper's format, DS and infractions per km, the DAgger data, the arithmetic
each row ran in, Figs 1-2, and a verdict computed from the numbers (``results/study_<preset>/``), plus the interim
report of the per-round curves. Everything here reads stage records; nothing runs an agent.
"""
from __future__ import annotations

import json
from dataclasses import asdict
from pathlib import Path
from typing import Any, Dict, List, Mapping, Optional, Sequence, Tuple

from benchmarks.study_presets import EVAL_SPLITS, MODES, PAPER_ROW_OF, PAPER_TABLES, StudyPreset
from carlalite_env.atomic import atomic_path, write_text
from carlalite_env.digest import file_sha256

SPLIT_TITLE = {"eval": "train town & weather", "test": "new town & weather"}
BC_SUFFIX, BC_LABEL = "-bcll", " + imitation BC (log-likelihood)"  # the BC baseline's stage/row names


def row_label(run: Mapping[str, Any], preset: StudyPreset) -> str:
    """A row's method column: the method, and its training seed where the preset trains more than one."""
    seed = run.get("train_seed", preset.seed)
    return run["method"] + (f" (train seed {seed})" if len(preset.train_seeds) > 1 and BC_LABEL not in run["mode"]
                            else "")


def _ms(d: Optional[Mapping[str, Any]], key: str, p: int = 1) -> str:
    if not d or key not in d:
        return "-"
    return f"{d[key]['mean']:.{p}f} +- {d[key]['std']:.{p}f}"


def _mean(d, key) -> float:
    return float(d[key]["mean"]) if d and key in d else float("nan")


def _ceiling_split(summary: Mapping[str, Any], split: str) -> Optional[Mapping[str, Any]]:
    """A ceiling's row for a split: its own, or (committed files have train/test) train for eval, noted."""
    if split in summary:
        return summary[split]
    if split == "eval" and "train" in summary:
        return summary["train"]
    return None


def best_over_rounds(res: Mapping[str, Any], split: str, key: str) -> Mapping[str, Any]:
    """The paper's "highest of all DAgger iterations" when every round ran on the final routes; otherwise the
    final-route score of the round chosen on the eval split's curve (results of stage_eval)."""
    if res["every_round_final"]:
        r = max(res["final"], key=lambda k: (_mean(res["final"][k]["summary"][split], key), k))
        return {"round": r, **res["final"][r]["summary"][split][key]}
    r = res["best_round"]
    return {"round": r, **res["final"][r]["summary"][split][key]}


def last_round_summary(res: Mapping[str, Any]) -> Mapping[str, Any]:
    """{split: summary} of the last DAgger round on the final routes (results of stage_finals)."""
    return res["final"][res["last_round"]]["summary"]


def _gap(a: Mapping[str, float], b: Mapping[str, float]) -> Tuple[float, float]:
    """(a - b, the two rows' summed std): a gap no larger than that spread is read as no difference."""
    return a["mean"] - b["mean"], a["std"] + b["std"]


def write_report(*, preset: StudyPreset, runs: Mapping[str, Any], ceilings: Mapping[str, Any], demos: Mapping[str, Any],
                 stages: Sequence[Mapping[str, Any]], out_dir: Path, command: str) -> Dict[str, Any]:
    """Tables 3-4, DS and infractions, Figs 1-2 and the verdict under ``out_dir`` (each file names ``command``)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    name = f"study_{preset.name}"
    head = f"<!-- made by: {command} -->\n\nCommand: `{command}`\n\n"
    L: List[str] = [f"# The study ({preset.name}): pre-training methods x agent modes, CILRS by DAgger with the coach", ""]
    any_run = next(iter(runs.values()), None)
    notes = any_run["eval"]["final"][any_run["eval"]["last_round"]]["routes_note"] if any_run else {}
    curve_notes = any_run["eval"]["curve"][0]["routes_note"] if any_run else {}
    L += [f"Preset `{preset.name}`: {preset.arch} at {preset.image_size} px, {len(runs)} runs, rounds 0..{preset.rounds}, "
          f"{demos.get('frames')} shared demonstration frames ({demos.get('episodes')} episodes, "
          f"{demos.get('noisy_steps')} of {demos.get('visited_steps')} steps with recovery noise), round cap "
          f"{preset.frame_cap} frames, eval seeds {list(preset.eval_seeds)}, {preset.traffic} traffic"
          + (f", episodes capped at {preset.eval_max_episode_steps} steps" if preset.eval_max_episode_steps else "")
          + f"; demonstrations and DAgger labels by the coach `{preset.coach}`"
          + (f" (sha256 {file_sha256(preset.coach_path)[:12]})" if preset.coach_path.is_file() else "") + ".",
          "", "Final/best rounds: " + "; ".join(f"{s}: {n}" for s, n in notes.items()) + ". Per-round curves: "
          + "; ".join(f"{s}: {n}" for s, n in curve_notes.items()) + ".", "",
          "\"Route completion\" (the paper's name) = success rate: routes fully completed; \"distance completion\" "
          "= RC, the mean % of route distance. Mean +- std over eval seeds. \"best\" = "
          + ("the highest over DAgger rounds (the paper's protocol: every round ran on the final routes)"
             if any_run and any_run["eval"]["every_round_final"] else
             "the round with the best eval-split DS on the per-round curve, scored on the final routes "
             "(rounds are not chosen on the test split)") + "; \"last\" = round " + str(preset.rounds) + ".", ""]

    paper_cols = lambda m, metric: PAPER_TABLES[metric].get(PAPER_ROW_OF.get(m, ""), None)  # noqa: E731
    payload_rows = []
    for title, metric in (("Table 3: route completion (success %)", "success_rate"),
                          ("Table 4: distance completion (RC %)", "route_completion")):
        pk = "success" if metric == "success_rate" else "route_completion"
        L += [f"## {title}", "", "| method | mode | best: train town & weather | best: new town & weather | best round | "
              "last: train town & weather | last: new town & weather | paper: train | paper: new |",
              "|---|---|---|---|---|---|---|---|---|"]
        for key, run in runs.items():
            res = run["eval"]
            b = {s: best_over_rounds(res, s, metric) for s in EVAL_SPLITS}
            last = last_round_summary(res)
            pc = paper_cols(run["method"], pk) if run["mode"] in MODES else None  # the paper has no BC row
            paper = (f"{pc[0][0]} +- {pc[0][1]} ({PAPER_ROW_OF[run['method']]})", f"{pc[1][0]} +- {pc[1][1]}") if pc else ("-", "-")
            L.append(f"| {row_label(run, preset)} | {run['mode']} | {b['eval']['mean']:.1f} +- {b['eval']['std']:.1f} | "
                     f"{b['test']['mean']:.1f} +- {b['test']['std']:.1f} | {b['eval']['round']}/{b['test']['round']} | "
                     f"{_ms(last['eval'], metric)} | {_ms(last['test'], metric)} | {paper[0]} | {paper[1]} |")
            payload_rows.append({"table": pk, "method": run["method"], "mode": run["mode"],
                                 "train_seed": run.get("train_seed", preset.seed),
                                 "best": {s: b[s] for s in EVAL_SPLITS},
                                 "last": {s: last[s][metric] for s in EVAL_SPLITS}})
        for cname, c in ceilings.items():
            ev, te = _ceiling_split(c["summary"], "eval"), _ceiling_split(c["summary"], "test")
            L.append(f"| {cname} (ceiling) | - | {_ms(ev, metric)} | {_ms(te, metric)} | - | {_ms(ev, metric)} | "
                     f"{_ms(te, metric)} | - | - |")
        L.append("")
    if any(c.get("note", "").startswith("committed") for c in ceilings.values()):
        L += ["Ceiling rows from committed files: " + "; ".join(f"{k}: `{c['file']}` (`{c.get('command')}`)"
                                                               for k, c in ceilings.items())
              + ". Those ran the train split (train weathers) where the study's rows run eval (eval weathers), "
                "on all routes.", ""]

    L += ["## Driving score and infractions per km (last round)", "",
          "| method | mode | split | DS | penalty | coll. ped/km | coll. veh/km | coll. layout/km | red light/km | "
          "stop/km | route dev/km | blocked eps |", "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    rows_ds = [(row_label(r, preset), r["mode"], last_round_summary(r["eval"])) for r in runs.values()]
    rows_ds += [(f"{k} (ceiling)", "-", {s: _ceiling_split(c["summary"], s) for s in EVAL_SPLITS}) for k, c in ceilings.items()]
    for m, mode, summ in rows_ds:
        for s in EVAL_SPLITS:
            d = summ.get(s)
            if not d:
                continue
            L.append(f"| {m} | {mode} | {SPLIT_TITLE[s]} | {_ms(d, 'driving_score')} | {_ms(d, 'infraction_penalty', 3)} | "
                     f"{_ms(d, 'collisions_pedestrian_per_km', 3)} | {_ms(d, 'collisions_vehicle_per_km', 3)} | "
                     f"{_ms(d, 'collisions_layout_per_km', 3)} | {_ms(d, 'red_light_per_km', 3)} | "
                     f"{_ms(d, 'stop_infraction_per_km', 3)} | {_ms(d, 'route_dev_per_km', 3)} | "
                     f"{_ms(d, 'blocked_episodes')} |")
    L.append("")

    L += ["## DAgger data per round", "", "| method | mode | round | visited steps | frames kept | frames used | train frames |",
          "|---|---|---|---|---|---|---|"]
    for run in runs.values():
        for row in run["dagger"]["log"]:
            L.append(f"| {row_label(run, preset)} | {run['mode']} | {row['round']} | {row['visited_steps']} | {row['frames_kept']} | "
                     f"{row.get('frames_used', '-')} | {row['train_frames']} |")
    L.append("")

    L += ["## Arithmetic (from the stage records)", "", "| method | mode | training | torch threads | evaluation f_E |",
          "|---|---|---|---|---|"]
    for run in runs.values():
        a = run.get("arithmetic", {})
        L.append(f"| {row_label(run, preset)} | {run['mode']} | {a.get('training', '-')} | {a.get('threads') or '-'} | "
                 f"{a.get('evaluation', '-')} |")
    L += ["", f"Preset `{preset.name}`: train_precision={preset.train_precision}, eval_precision={preset.eval_precision}; auto is "
          "bf16 where the CPU has bf16 units (amx_bf16 or avx512_bf16 in its flags) and fp32 elsewhere "
          "(agents/hardware.py). A frozen row's head trains in fp32; '-': a record made before its stage kept it.", ""]

    figs = write_figures(preset=preset, runs=runs, out_dir=out_dir, command=command)
    L += ["## Figures 1-2 (per DAgger round)", "", "Lines: the per-round curves on the curve routes; hollow diamonds: "
          "the best and last rounds on all routes x seeds (the tables' numbers).", ""] + [f"![{f}]({f})" for f in figs] + [""]
    verdict = make_verdict(runs=runs, preset=preset)
    L += ["## Verdict (generated from the numbers above)", ""] + [f"- {v}" for v in verdict] + [""]
    # "every process": the stage's seconds sum every process that worked on it (_clock); a record without
    # "seconds_last_process" holds its last process's seconds only, so where one is "no" the total is a lower bound
    L += ["## Stages", "", "| stage | folder | seconds | every process | cached now |", "|---|---|---|---|---|"]
    L += [f"| {s['stage']} | {s['folder']} | {s['seconds']} | {'yes' if s.get('every_process') else 'no'} "
          f"| {s['cached']} |" for s in stages]
    total = sum(float(s["seconds"]) for s in stages)
    partial = sum(not s.get("every_process") for s in stages)
    note = f"; {partial} stages count their last process only" if partial else ""
    L += [f"| total | | {total:.0f} ({total / 3600:.2f} h{note}) | | |", ""]
    md = head + "\n".join(L)
    write_text(out_dir / f"{name}.md", md)
    payload = {"command": command, "preset": asdict(preset), "rows": payload_rows, "runs": runs, "ceilings": ceilings,
               "demos": demos, "verdict": verdict, "stages": list(stages), "figures": figs}
    write_text(out_dir / f"{name}.json", json.dumps(payload, indent=1, sort_keys=True, default=float) + "\n")
    return payload


def write_curves_report(*, preset: StudyPreset, curves: Mapping[str, Any], out_dir: Path, command: str) -> Path:
    """The interim report, once every method's per-round curves are in (before the long final evaluations):
    ``study_<preset>_curves.md`` with each round's success, RC and DS per split, and Figs 1-2."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = {}
    for key, (m, mode, seed, dag, cur) in curves.items():
        runs[key] = {"method": m, "mode": mode.replace(BC_SUFFIX, BC_LABEL), "train_seed": seed, "dagger": dag,
                     "eval": {"curve": {int(r): v for r, v in cur.items()}}}
    L = [f"<!-- made by: {command} -->", "", f"Command: `{command}`", "",
         f"# The study ({preset.name}), interim: every round on the curve routes", ""]
    first = next(iter(runs.values()))["eval"]["curve"]
    notes = first[min(first)]["routes_note"]
    L += ["Routes: " + "; ".join(f"{s}: {n}" for s, n in notes.items())
          + f". Seeds {list(preset.curve_seeds or preset.eval_seeds)}. The final tables (all routes x "
          f"{len(preset.eval_seeds)} seeds, best and last rounds) come in study_{preset.name}.md when the final "
          "evaluations are done.", "",
          "| method | mode | round | train frames | split | success % | RC % | DS | routes x seeds |",
          "|---|---|---|---|---|---|---|---|---|"]
    for run in runs.values():
        frames = {int(r["round"]): r["train_frames"] for r in run["dagger"]["log"]}
        for r, res in sorted(run["eval"]["curve"].items()):
            for split in EVAL_SPLITS:
                d = res["summary"][split]
                one = len(d["seeds"]) == 1  # no spread to show over one seed
                cell = (lambda k: f"{d[k]['mean']:.1f}") if one else (lambda k: _ms(d, k))  # noqa: E731
                L.append(f"| {row_label(run, preset)} | {run['mode']} | {r} | {frames.get(r, '-')} | {SPLIT_TITLE[split]} | "
                         f"{cell('success_rate')} | {cell('route_completion')} | {cell('driving_score')} | "
                         f"{d['routes']['mean']:.0f} x {len(d['seeds'])} |")
    figs = write_figures(preset=preset, runs=runs, out_dir=out_dir, command=command)
    L += ["", "## Figures 1-2 (per DAgger round, curve routes)", ""] + [f"![{f}]({f})" for f in figs] + [""]
    path = out_dir / f"study_{preset.name}_curves.md"
    write_text(path, "\n".join(L))
    return path


def _all_route_finals(run: Mapping[str, Any]) -> Mapping[int, Any]:
    """The rounds scored on all routes apart from the curve ({} in the interim report and where every round ran
    on the final routes, since the curve is then those scores)."""
    return {} if run["eval"].get("every_round_final", True) else run["eval"].get("final", {})


def write_figures(*, preset: StudyPreset, runs: Mapping[str, Any], out_dir: Path, command: str) -> List[str]:
    """Fig 1 (success %) and Fig 2 (RC %) per DAgger round: train vs new conditions, one line per method/mode."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names, colours = [], {}
    for fig_no, metric, label in ((1, "success_rate", "route completion (success %)"),
                                  (2, "route_completion", "distance completion (RC %)")):
        fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
        top = 5.0  # percent: an all-zero figure still reads as "0 of 100", not as noise around 0
        for ax, split in zip(axes, EVAL_SPLITS):
            for key, run in runs.items():
                curve = run["eval"]["curve"]
                rs = sorted(curve)
                m = [curve[r]["summary"][split][metric]["mean"] for r in rs]
                s = [curve[r]["summary"][split][metric]["std"] for r in rs]
                # one colour per method; the mode is the line style (a BC row is one point: round 0)
                ls = "-" if run["mode"].startswith("finetune") else "--"
                colour = colours.setdefault(run["method"], f"C{len(colours)}")
                ax.errorbar(rs, m, yerr=s, ls=ls, color=colour, marker="s" if BC_LABEL in run["mode"] else "o",
                            capsize=3, label=f"{row_label(run, preset)} ({run['mode']})")
                final = _all_route_finals(run)
                for r, res in sorted(final.items()):  # the best and last rounds on all routes: hollow, beside
                    d = res["summary"][split][metric]
                    ax.errorbar([int(r) + 0.06], [d["mean"]], yerr=[d["std"]], color=colour, marker="D", ms=6,
                                mfc="none", ls="none", capsize=2)
                top = max(top, *(v + e for v, e in zip(m, s)),
                          *(f["summary"][split][metric]["mean"] for f in final.values()))
            ax.set_title(SPLIT_TITLE[split])
            ax.set_xlabel("DAgger round")
            ax.set_xticks(range(preset.rounds + 1))
            ax.grid(alpha=0.3)
        axes[0].set_ylabel(label)
        axes[0].set_ylim(0, top * 1.1)
        if any(_all_route_finals(r) for r in runs.values()):
            axes[0].errorbar([], [], color="grey", marker="D", mfc="none", ls="none", label="hollow: all routes x seeds")
        handles = [h for a in axes for h in zip(*a.get_legend_handles_labels())]
        axes[1].legend(*zip(*dict((lbl, (h, lbl)) for h, lbl in handles).values()), fontsize=7)
        fig.suptitle(f"Fig. {fig_no}: {label} per DAgger round ({preset.name})")
        fig.text(0.01, 0.01, command, fontsize=6, color="grey")  # the command that made it, on the figure itself
        fig.tight_layout(rect=(0, 0.03, 1, 1))
        fname = f"study_{preset.name}_fig{fig_no}_{metric}.png"
        with atomic_path(out_dir / fname) as tmp:
            fig.savefig(tmp, dpi=110, metadata={"Description": command})
        plt.close(fig)
        names.append(fname)
    return names


def seed_mean(group: Sequence[Mapping[str, Any]], split: str, metric: str) -> Dict[str, Any]:
    """One method's best-round score over its training runs: the mean of their means, "std" the mean eval-seed std,
    "train_std" the std over the training runs (0 for one), "seeds" each run's mean."""
    import numpy as np

    bs = [best_over_rounds(r["eval"], split, metric) for r in group]
    means = [float(b["mean"]) for b in bs]
    return {"mean": float(np.mean(means)), "std": float(np.mean([b["std"] for b in bs])),
            "train_std": float(np.std(means)), "seeds": means}


def make_verdict(*, runs: Mapping[str, Any], preset: StudyPreset) -> List[str]:
    """Sentences computed from the results: the paper's ordering, the seed spread, a success step's worth. A method
    with several training seeds is scored by the mean of their best rounds."""
    out = []
    for mode in preset.modes:
        rs: Dict[str, List[Mapping[str, Any]]] = {}
        for r in runs.values():
            if r["mode"] == mode:
                rs.setdefault(r["method"], []).append(r)
        if not rs:
            continue
        for metric, what in (("success_rate", "best success %"), ("route_completion", "best RC %")):
            for split in EVAL_SPLITS:
                score = {m: seed_mean(g, split, metric) for m, g in rs.items()}
                order = sorted(score, key=lambda m: -score[m]["mean"])
                text = f"{order[0]} {score[order[0]]['mean']:.1f} +- {score[order[0]]['std']:.1f}"
                for prev, m in zip(order, order[1:]):
                    sign = ">" if score[prev]["mean"] > score[m]["mean"] else "="
                    text += f" {sign} {m} {score[m]['mean']:.1f} +- {score[m]['std']:.1f}"
                out.append(f"{mode}, {SPLIT_TITLE[split]}, {what}: {text}")
                several = {m: sc for m, sc in score.items() if len(sc["seeds"]) > 1}
                if several:  # the spread between trainings of one recipe, beside the eval seeds' std
                    out.append(f"{mode}, {SPLIT_TITLE[split]}, {what} per training seed (std over training seeds | "
                               "mean std over eval seeds): " + "; ".join(
                                   f"{m} " + " / ".join(f"{v:.1f}" for v in sc["seeds"])
                                   + f" ({sc['train_std']:.1f} | {sc['std']:.1f})" for m, sc in several.items()))
        if "random" in rs and len(rs) > 1:  # the control every pre-trained row is read against
            for split in EVAL_SPLITS:
                ctrl = seed_mean(rs["random"], split, "route_completion")
                parts = []
                for m, g in rs.items():
                    if m == "random":
                        continue
                    b = seed_mean(g, split, "route_completion")
                    gap, spread = _gap(b, ctrl)
                    parts.append(f"{m} {gap:+.1f}" + (" (within the seed spread)" if abs(gap) <= spread else ""))
                out.append(f"{mode}, {SPLIT_TITLE[split]}: best RC against the random-encoder control ("
                           f"{ctrl['mean']:.1f}; a gap within the two rows' summed std is marked): " + ", ".join(parts))
        if not any(r["eval"]["every_round_final"] for g in rs.values() for r in g) and len(rs) > 1:
            # +- is over eval seeds of one trained agent: training noise is not in it. The change between one
            # method's own rounds (same encoder, a little more data) bounds what a between-method gap can mean.
            for split in EVAL_SPLITS:
                best = {m: seed_mean(g, split, "route_completion")["mean"] for m, g in rs.items()}
                own = {m: max(abs(best_over_rounds(r["eval"], split, "route_completion")["mean"]
                                  - last_round_summary(r["eval"])[split]["route_completion"]["mean"]) for r in g)
                       for m, g in rs.items()}
                widest = max(own, key=own.get)
                out.append(f"{mode}, {SPLIT_TITLE[split]}: the methods' best RC spans {max(best.values()) - min(best.values()):.1f}"
                           f" points; one method's own best and last rounds differ by up to {own[widest]:.1f} ({widest}). "
                           "Each row is one trained agent per round, and +- is over eval seeds only, so a gap smaller "
                           "than the round-to-round change ranks nothing")
        if "dino" in rs and any(b in rs for b in ("supervised", "imagenet")):
            base = "imagenet" if "imagenet" in rs else "supervised"
            d = seed_mean(rs["dino"], "test", "success_rate")
            b = seed_mean(rs[base], "test", "success_rate")
            gap, spread = _gap(d, b)
            pd, pb = PAPER_TABLES["success"]["DINO"][1][0], PAPER_TABLES["success"]["ImageNet baseline"][1][0]
            if abs(gap) <= spread:  # a gap inside the seed spread (0 = 0 included) settles nothing either way
                answer = "is not resolved"
                why = (" (neither completes a route)" if d["mean"] == b["mean"] == 0
                       else f", within the seed spread (summed std) of {spread:.1f}")
            else:
                answer = "holds" if gap > 0 else "does not hold"
                why = f", against a seed spread (summed std) of {spread:.1f}"
            out.append(f"{mode}: the paper's headline (DINO above the supervised baseline in new towns & weathers: "
                       f"{pd} vs {pb}) {answer} here: dino - {base} = {gap:+.1f} points{why}")
    by = {(r["method"], r["mode"]): r for r in runs.values() if r.get("train_seed", preset.seed) == preset.seed}
    for (m, mode), r in by.items():
        if mode == "finetune" and (m, "frozen") in by:  # what fine-tuning adds to the same encoder
            parts = []
            for split in EVAL_SPLITS:
                a = best_over_rounds(r["eval"], split, "route_completion")
                b = best_over_rounds(by[(m, "frozen")]["eval"], split, "route_completion")
                parts.append(f"{SPLIT_TITLE[split]} {a['mean'] - b['mean']:+.1f}")
            out.append(f"{m}: best RC of finetune - frozen: " + ", ".join(parts))
        if mode.endswith(BC_LABEL) and (m, mode[: -len(BC_LABEL)]) in by:  # the loss, same network and data
            base = mode[: -len(BC_LABEL)]
            parts = []
            for split in EVAL_SPLITS:
                a = best_over_rounds(r["eval"], split, "route_completion")
                b = best_over_rounds(by[(m, base)]["eval"], split, "route_completion")
                parts.append(f"{SPLIT_TITLE[split]} {a['mean']:.1f} vs {b['mean']:.1f}")
            out.append(f"{m}, {base}: RC of imitation BC (log-likelihood, round 0) vs the paper's L1 loss (best over "
                       f"DAgger rounds): " + ", ".join(parts))
    r0 = next(iter(runs.values()), None)
    if r0:
        last = last_round_summary(r0["eval"])
        for split in EVAL_SPLITS:
            n_routes = int(last[split]["routes"]["mean"])
            n_seeds = len(last[split]["seeds"])
            out.append(f"{SPLIT_TITLE[split]}: {n_routes} routes x {n_seeds} seeds, so one route more completed in one "
                       f"seed moves the mean success by {100.0 / n_routes / n_seeds:.2f} points and in every seed by "
                       f"{100.0 / n_routes:.2f}")
        stds = [best_over_rounds(r["eval"], s, "success_rate")["std"] for r in runs.values() for s in EVAL_SPLITS]
        out.append(f"seed spread of the best success %: std {min(stds):.1f} to {max(stds):.1f} points over the rows")
    return out


"""``clutchd demo``: the papers' experiments on the virtual vehicle, clutchd's figures beside theirs.

Every experiment is a closed loop in this machine: the virtual vehicle and the
real daemon on one simulated clock, frames encoded, sent over an in-process
python-can bus and decoded (``hil.closed_loop``). Experiments run in parallel
processes; each writes a CSV of its ticks (and PNGs with the ``plot`` extra).
"""

from __future__ import annotations

import csv
import multiprocessing as mp
import time
from concurrent.futures import ProcessPoolExecutor, wait
from dataclasses import dataclass, replace
from pathlib import Path

from tqdm import tqdm

from clutchd import config as config_mod
from clutchd import metrics

PAPER = {
    "estimate_rms": "6.5278",
    "track_start": "10.2108",
    "track_converged": "3.745",
    "l_c07": f"{1 / 0.7:.3f} (+-0.1)",
    "l_c15": f"{1 / 1.5:.3f} (+-0.1)",
}


@dataclass(frozen=True)
class Experiment:
    name: str  # as the table and the figure's title say it
    file: str  # the CSV's and PNG's name, without the suffix
    scenario: str
    method: str = "independent"
    torque_factor: float = 1.0
    duration_s: float | None = None
    learn: bool = True


EXPERIMENTS = (
    Experiment("idle-slip 400 s", "idle-slip-400s-independent", "idle-slip"),
    Experiment("idle-slip 1500 s, independent", "idle-slip-1500s-independent", "idle-slip-long"),
    Experiment("idle-slip 1500 s, RLS", "idle-slip-1500s-rls", "idle-slip-long", method="rls"),
    Experiment("idle-slip 1500 s, nothing learned", "idle-slip-1500s-nothing-learned",
               "idle-slip-long", learn=False),
    Experiment("drive, c = 0.7", "drive-c0.7", "drive", torque_factor=0.7),
    Experiment("drive, c = 1.5", "drive-c1.5", "drive", torque_factor=1.5),
    # a wrong engine torque map at idle, where no net-torque period can correct l (issue 20)
    Experiment("idle-slip-hard 400 s, c = 1.5, nothing learned", "idle-slip-hard-400s-c1.5-nothing-learned",
               "idle-slip-hard", torque_factor=1.5, duration_s=400.0, learn=False),
    Experiment("idle-slip-hard 400 s, c = 1.5", "idle-slip-hard-400s-c1.5", "idle-slip-hard", torque_factor=1.5,
               duration_s=400.0),
)
QUICK_DURATION_S = {"idle-slip": 120.0, "idle-slip-long": 240.0, "drive": 240.0, "idle-slip-hard": 120.0}

_simulated_s = None  # in a worker: shared with the others, each experiment's simulated time so far


def _init_worker(simulated_s) -> None:
    global _simulated_s
    _simulated_s = simulated_s


def run_experiment(i: int, exp: Experiment, config_path: str | None, out_dir: str) -> dict:
    """In a worker of ``main``'s pool; ``i``: the experiment's slot in the shared progress."""
    from clutchd import hil
    from clutchd.sim.scenario import load_scenario, scenario_with

    cfg = config_mod.load(config_path)
    cfg = replace(cfg, control=replace(cfg.control, tptm=replace(cfg.control.tptm, method=exp.method,
                                                                 learn=exp.learn)))
    sc = load_scenario(exp.scenario)
    changes = {"engine_ecu.torque_factor": exp.torque_factor}
    if exp.duration_s is not None:
        changes["duration_s"] = exp.duration_s
    sc = scenario_with(sc, **changes)

    def report(t_s: float, _end_s: float) -> None:
        _simulated_s[i] = t_s

    t0 = time.perf_counter()
    r = hil.closed_loop(sc, cfg, progress=report)
    wall_s = time.perf_counter() - t0
    a = metrics.align(r)
    n_eng = metrics.engagements(a)
    fig = {"name": exp.name, "sim_s": sc.duration_s, "wall_s": wall_s, "engagements": n_eng,
           "estimate_rms": metrics.estimate_rms_nm(a),
           "estimate_rms_paper": metrics.estimate_rms_nm(a, estimate="est_paper_nm"),
           "estimate_rms_fused": metrics.estimate_rms_nm(a, estimate="est_fused_nm"), "l_final": float(a.l_hat[-1]),
           "l_true": float(a.l_true[-1])}
    if n_eng >= 3:
        fig["track_start"] = metrics.tracking_rms_nm(a, range(1, 4))
        k = len(a.t_s) - 1
        fig["alpha_err"], fig["beta_err"] = metrics.learned_error(a, k)
    if n_eng >= 32:
        fig["track_converged"] = metrics.tracking_rms_nm(a, range(30, 33))
    if n_eng >= 3:
        fig["track_last"] = metrics.tracking_rms_nm(a, range(n_eng - 2, n_eng + 1))
    path = Path(out_dir) / f"{exp.file}.csv"
    _write_csv(path, a)
    fig["csv"] = str(path)
    fig["png"] = _plot(path.with_suffix(".png"), a, exp.name)
    return fig


def _write_csv(path: Path, a: metrics.Aligned) -> None:
    cols = ("t_s", "est_nm", "true_nm", "req_nm", "alpha_hat", "alpha_true", "beta_hat", "beta_true",
            "l_hat", "l_true")
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(("t", "est_clutch_torque", "true_clutch_torque", "clutch_torque_req", "slope_gain",
                    "true_slope_gain", "parallel_shift", "true_parallel_shift", "torque_constant",
                    "true_torque_constant"))
        for row in zip(*(getattr(a, c) for c in cols)):
            w.writerow(f"{v:.6g}" for v in row)


def _plot(path: Path, a: metrics.Aligned, title: str) -> str | None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    fig, ax = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    ax[0].plot(a.t_s, a.req_nm, "k--", lw=0.8, label="request")
    ax[0].plot(a.t_s, a.true_nm, lw=0.8, label="true clutch torque")
    ax[0].plot(a.t_s, a.est_nm, lw=0.8, label="estimate")
    ax[0].set_ylabel("Nm")
    ax[0].legend(loc="upper right")
    for i, (hat, true, label) in enumerate(((a.alpha_hat, a.alpha_true, "slope gain alpha"),
                                            (a.beta_hat, a.beta_true, "parallel shift beta (bar)"),
                                            (a.l_hat, a.l_true, "torque constant l"))):
        ax[i + 1].plot(a.t_s, true, "k--", lw=0.8, label="truth")
        ax[i + 1].plot(a.t_s, hat, lw=1.0, label="clutchd")
        ax[i + 1].set_ylabel(label)
        ax[i + 1].legend(loc="upper right")
    ax[-1].set_xlabel("t (s)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return str(path)


def _fmt(v, spec=".2f") -> str:
    return "-" if v is None else format(v, spec)


def table(figs: list[dict]) -> str:
    by = {f["name"]: f for f in figs}
    g = lambda name, key: by.get(name, {}).get(key)  # noqa: E731
    ind, rls = "idle-slip 1500 s, independent", "idle-slip 1500 s, RLS"
    unlearned = _fmt(g("idle-slip 1500 s, nothing learned", "track_start"))
    rows = [
        ("clutch torque estimate RMS error, Nm (idle-slip 400 s)", PAPER["estimate_rms"],
         _fmt(g("idle-slip 400 s", "estimate_rms")), _fmt(g(rls, "estimate_rms"))),
        ("  the paper's observer / the fused filter, Nm", "-",
         f'{_fmt(g("idle-slip 400 s", "estimate_rms_paper"))} / {_fmt(g("idle-slip 400 s", "estimate_rms_fused"))}',
         f'{_fmt(g(rls, "estimate_rms_paper"))} / {_fmt(g(rls, "estimate_rms_fused"))}'),
        ("tracking RMS, engagements 1-3, nothing learned (nominal map), Nm", "-", unlearned, unlearned),
        ("tracking RMS, engagements 1-3, Nm (Table I)", PAPER["track_start"],
         _fmt(g(ind, "track_start")), _fmt(g(rls, "track_start"))),
        ("tracking RMS, engagements 30-32, Nm (Table I)", PAPER["track_converged"],
         _fmt(g(ind, "track_converged")), _fmt(g(rls, "track_converged"))),
        ("slope gain alpha, final relative error", "-",
         _fmt(g(ind, "alpha_err"), "+.2%"), _fmt(g(rls, "alpha_err"), "+.2%")),
        ("parallel shift beta, final error, bar", "-",
         _fmt(g(ind, "beta_err"), "+.3f"), _fmt(g(rls, "beta_err"), "+.3f")),
        ("tracking RMS, last 3 engagements, neutral idle slip, c = 1.5: nothing learned / learned, Nm", "-",
         f'{_fmt(g("idle-slip-hard 400 s, c = 1.5, nothing learned", "track_last"))} / '
         f'{_fmt(g("idle-slip-hard 400 s, c = 1.5", "track_last"))}', "-"),
        ("torque constant, c = 0.7 (truth 1.429)", PAPER["l_c07"],
         _fmt(g("drive, c = 0.7", "l_final"), ".3f"), "-"),
        ("torque constant, c = 1.5 (truth 0.667)", PAPER["l_c15"],
         _fmt(g("drive, c = 1.5", "l_final"), ".3f"), "-"),
    ]
    head = ("figure", "paper", "clutchd (independent)", "clutchd (RLS)")
    widths = [max(len(str(r[i])) for r in rows + [head]) for i in range(4)]
    line = lambda r: "  ".join(str(c).ljust(w) for c, w in zip(r, widths))  # noqa: E731
    return "\n".join([line(head), "  ".join("-" * w for w in widths)] + [line(r) for r in rows])


def main(args) -> int:
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    exps = EXPERIMENTS
    if args.quick:
        exps = tuple(replace(e, duration_s=QUICK_DURATION_S[e.scenario]) for e in exps)
    config_mod.load(args.config)  # fail here, once, on a bad config
    total_s = 0.0
    from clutchd.sim.scenario import load_scenario

    for e in exps:
        total_s += e.duration_s if e.duration_s is not None else load_scenario(e.scenario).duration_s
    ctx = mp.get_context("spawn")
    simulated_s = ctx.Array("d", len(exps), lock=False)  # one writer a slot: no lock
    t0 = time.perf_counter()
    # on stderr, and only where that is a terminal (disable=None)
    with ProcessPoolExecutor(max_workers=max(1, args.jobs), mp_context=ctx, initializer=_init_worker,
                             initargs=(simulated_s,)) as pool, \
            tqdm(total=round(total_s), desc="simulated", unit="s", disable=None) as bar:
        futures = [pool.submit(run_experiment, i, e, args.config, str(out)) for i, e in enumerate(exps)]
        while wait(futures, timeout=0.2).not_done:
            bar.update(int(sum(simulated_s)) - bar.n)
        bar.update(bar.total - bar.n)
        figs = [f.result() for f in futures]
    wall_s = time.perf_counter() - t0
    print(table(figs))
    print()
    if all(f["png"] is None for f in figs):
        print("figures: pip install 'clutchd[plot]' (matplotlib) to get PNGs beside the CSVs")
    sim_s = sum(f["sim_s"] for f in figs)
    print(f"{len(figs)} experiments, {sim_s:.0f} s simulated in {wall_s:.0f} s "
          f"({sim_s / wall_s:.0f}x real time with {args.jobs} processes); wrote:")
    print("\n".join(p for f in figs for p in (f["csv"], f["png"]) if p is not None))
    return 0

"""``dsmc-pin tune CONTROLLER --campaign FILE --trials N``: a controller's gains tuned on a campaign.

The search is Optuna's (a kept library, not a hand-written optimiser: TPE by default,
CMA-ES with ``--sampler cmaes``), over the controller's declared gains:

* a gain declared with ``gain(..., tune=(lo, hi))`` is searched in [lo, hi],
  log-uniformly when lo > 0, uniformly otherwise;
* a gain declared ``tune=False`` is never searched;
* a gain with no declaration (None) whose default is one finite number d > 0 is
  searched log-uniformly in [d / 4, 4 d] (:data:`DEFAULT_SPAN`); the others (0, inf,
  None, one value per joint) are not;

one scalar per gain, applied to every joint.  A controller with no gain to search is
refused.  The default gains (where they lie in the range) are the study's first trial.

**Scenarios.** The campaign's samples ``--train-seeds A:B`` (sample indices, the pair
ids of a paired campaign; a random campaign is drawn far enough to hold them, the
first samples do not depend on how many are drawn) are the training set, and
``--holdout-seeds C:D`` (disjoint) the held-out set.  On a campaign with a paired axis
``CONTROLLER`` names one of its values (its label, as the summary prints it: e.g. a
variant ``dsmc+diag``), and its runs are the scenarios; otherwise every scenario has
its controller replaced by ``CONTROLLER`` (its gains kept when the campaign's
controller is the same).  A trial runs its scenarios through the campaign engine in
this process (:func:`~.runner.make_chunks`, :func:`~.runner.run_chunk`): they batch
exactly as a campaign's do.

**Objective** (maximised): the strict success rate of :mod:`dsmc_pin.verdict` on the
training set, ties broken by the median torque TV (N·m/s, ``--tie-break tv``, the
default) or the median worst final error (rad, ``--tie-break error``), combined
lexicographically into one scalar:

    objective = (S + 1 / (1 + m)) / n

S the successes out of n scenarios and m >= 0 the tie-break median (a run without a
value counts as +inf, 1 / (1 + m) = 0): 1 / (1 + m) lies in (0, 1], so one more
success always outweighs any tie-break, and among equal S a smaller m wins.

**Study.** The study lives in an Optuna storage: SQLite by default
(``sqlite:///<preset without .toml>.db``, beside the preset), or any ``--storage``
URL; ``--study`` names it.  ``--trials N`` is the study's budget of finished trials,
whatever process ran them: a rerun of the same command continues the study until it
holds N, and several processes (or machines sharing a database) may run it at once,
each with its own ``--seed``.  A study records what it was started for (controller,
campaign identity, split, tie-break, search space) and refuses to continue for
anything else.

At the end the best trial's gains are evaluated on the held-out set, beside the
default gains, and written (atomically, tomli-w) as a controller preset file
(:class:`dsmc_pin.config.PresetFile`: ``controller``, ``[gains]``, and ``[tuning]``
with the figures), which a scenario or campaign names with ``[controller] preset``.

Optuna is optional (``pip install "dsmc-pin[tune]"``); without it the command stops
with that hint (exit 2).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import re
import statistics
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

from ..errors import DsmcError, ParameterError, ScenarioError

__all__ = ["DEFAULT_SPAN", "GainRange", "Evaluation", "add_parser", "evaluate", "objective_value", "run",
           "search_space"]

#: An undeclared gain with default d > 0 is searched in [d / DEFAULT_SPAN, d · DEFAULT_SPAN].
DEFAULT_SPAN = 4.0
_INSTALL = 'pip install "dsmc-pin[tune]"'
#: Attempts at opening (creating) the study: concurrent creators of one SQLite file race.
_OPEN_ATTEMPTS = 8


class GainRange(NamedTuple):
    """The range one gain is searched in."""

    name: str
    low: float
    high: float
    log: bool
    default: float | None       # the controller's default, when it is one number
    declared: bool              # from gain(tune=...) rather than derived from the default


class Evaluation(NamedTuple):
    """A set of gains on a set of scenarios."""

    n: int
    successes: int
    tie: float                  # the tie-break median (inf when no run has the value)
    objective: float
    torque_tv_median: float
    worst_error_median: float


def _optuna():
    try:
        import optuna
    except ImportError:
        raise DsmcError(f"`dsmc-pin tune` needs Optuna, which is not installed: {_INSTALL} "
                        "(or pip install optuna)") from None
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    return optuna


# ---------------------------------------------------------------------------- the search space
def search_space(controller: str) -> list[GainRange]:
    """The gains of ``controller`` that are searched, with their ranges (see the module doc)."""
    from ..controllers import CONTROLLERS
    from ..controllers.registry import Preset

    if controller not in CONTROLLERS:
        raise DsmcError(f"controller {controller!r} is unknown; valid: {sorted(CONTROLLERS)}")
    factory = CONTROLLERS[controller]
    params = factory.Params
    preset_defaults = dict(factory.defaults) if isinstance(factory, Preset) else {}
    declared = params.tunable_gains()
    out = []
    for f in dataclasses.fields(params):
        if f.name not in params.joint_fields():
            continue
        d = preset_defaults.get(f.name, f.default)
        default = float(d) if isinstance(d, (int, float)) and not isinstance(d, bool) and math.isfinite(d) else None
        tune = f.metadata.get("tune")
        if f.name in declared:
            lo, hi = declared[f.name]
            out.append(GainRange(f.name, lo, hi, lo > 0, default, True))
        elif tune is None and default is not None and default > 0:
            out.append(GainRange(f.name, default / DEFAULT_SPAN, default * DEFAULT_SPAN, True, default, False))
    if not out:
        raise DsmcError(f"controller {controller!r} has no gain to tune: none is declared with "
                        "gain(..., tune=(lo, hi)) and none has a single positive finite default")
    return out


# ---------------------------------------------------------------------------- scenarios
def _split(text: str, flag: str) -> range:
    m = re.fullmatch(r"\s*(\d+)\s*:\s*(\d+)\s*", text or "")
    if not m or int(m[1]) >= int(m[2]):
        raise DsmcError(f"{flag} expects START:STOP, sample indices with START < STOP (e.g. 0:64), got {text!r}")
    return range(int(m[1]), int(m[2]))


def _campaign_for(path: Path, needed: int):
    """The campaign of ``path``, a random one drawn to at least ``needed`` samples."""
    from ..scenarios import load_toml
    from .spec import Campaign, load_campaign

    campaign = load_campaign(path)
    if campaign.mode == "random" and (campaign.samples or 0) < needed:
        data = dict(load_toml(path))
        data["samples"] = needed      # the first samples do not depend on how many are drawn
        campaign = Campaign.from_dict(data, base_dir=path.parent, default_name=path.stem)
        campaign.source = path
    if campaign.sample_count < needed:
        raise DsmcError(f"campaign {campaign.name!r} has {campaign.sample_count} samples; the split needs "
                        f"sample indices up to {needed - 1}")
    return campaign


def _labels(campaign, planned) -> list[str]:
    from .summary import value_labels

    keys = list(campaign.pair or [])
    per_key = {k: value_labels([p.params.get(k) for p in planned]) for k in keys}
    return [" / ".join(per_key[k][i] for k in keys) for i in range(len(planned))]


def _select(campaign, controller: str, samples: set[int]) -> tuple[list, str, dict]:
    """The planned scenarios of ``samples`` for ``controller``, the controller's registered
    name, and the gains the scenarios fix (kept under the searched ones)."""
    planned = campaign.scenarios()
    if campaign.pair:
        labels = _labels(campaign, planned)
        if controller not in labels:
            raise DsmcError(f"campaign {campaign.name!r} pairs {campaign.pair}: name one of its values to tune, "
                            f"{sorted(set(labels))}, not {controller!r}")
        chosen = [p for p, lab in zip(planned, labels, strict=True) if lab == controller and p.sample in samples]
    else:
        chosen = [p for p in planned if p.sample in samples]
    names = {p.spec.get("controller", {}).get("name", "dsmc") for p in chosen}
    if campaign.pair:
        if len(names) != 1:
            raise DsmcError(f"the runs of {controller!r} use several controllers ({sorted(names)}); tune one")
        name = names.pop()
    else:
        name = controller
    fixed = {}
    gains = [p.spec.get("controller", {}).get("gains", {}) for p in chosen
             if p.spec.get("controller", {}).get("name", "dsmc") == name]
    if gains and all(g == gains[0] for g in gains):
        fixed = dict(gains[0])
    return chosen, name, fixed


def _retarget(p, name: str, gains: dict):
    from .spec import PlannedScenario, batch_group_key

    sc = p.scenario.with_changes({"controller": {"name": name, "gains": gains}})
    return PlannedScenario(p.index, p.seed, p.params, sc, sc.key(), batch_group_key(sc.spec), p.fault_index,
                           p.sample)


def objective_value(successes: int, n: int, tie: float) -> float:
    """(S + 1 / (1 + m)) / n (module doc); m = +inf or NaN adds nothing."""
    bonus = 1.0 / (1.0 + tie) if math.isfinite(tie) and tie >= 0 else 0.0
    return (successes + bonus) / n if n else 0.0


def _median(xs: list[float | None]) -> float:
    present = [x for x in xs if x is not None and math.isfinite(x)]
    return statistics.median(present) if present else math.inf


def evaluate(planned: Sequence, name: str, gains: dict, campaign, tie_break: str = "tv") -> Evaluation:
    """Run ``planned`` with controller ``name`` and ``gains`` through the campaign engine,
    in this process (chunks batched as the campaign's), and judge every run
    (:func:`dsmc_pin.verdict.judge_row`)."""
    from ..verdict import judge_row
    from .runner import make_chunks, make_executor

    items = [_retarget(p, name, gains) for p in planned]
    rows: dict[int, dict] = {}

    def commit(chunk, result):
        for r in result["rows"]:
            rows.setdefault(r["index"], r)

    make_executor(0).execute(make_chunks(items, campaign.chunk_size, campaign.base_dir), commit)
    verdicts = [judge_row(rows[p.index], p.scenario) for p in items]
    k = sum(v.success for v in verdicts)
    tv = _median([v.torque_tv for v in verdicts])
    err = _median([v.worst_final_error for v in verdicts])
    tie = tv if tie_break == "tv" else err
    return Evaluation(len(items), k, tie, objective_value(k, len(items), tie), tv, err)


# ---------------------------------------------------------------------------- the study
def _sampler(optuna, kind: str, seed: int):
    if kind == "tpe":
        return optuna.samplers.TPESampler(seed=seed)
    try:
        import cmaes  # noqa: F401  (Optuna's CMA-ES sampler needs it)
    except ImportError:
        raise DsmcError(f"--sampler cmaes needs the cmaes package: {_INSTALL} (or pip install cmaes)") from None
    return optuna.samplers.CmaEsSampler(seed=seed)


def _open_study(optuna, args, identity: dict):
    storage = args.storage
    if storage.startswith("sqlite:///"):
        Path(storage[len("sqlite:///"):]).parent.mkdir(parents=True, exist_ok=True)
    sampler = _sampler(optuna, args.sampler, args.seed)
    for attempt in range(_OPEN_ATTEMPTS):
        try:
            study = optuna.create_study(storage=storage, study_name=args.study, direction="maximize",
                                        sampler=sampler, load_if_exists=True)
            break
        except (ValueError, ImportError) as exc:       # a bad URL, a missing driver
            raise DsmcError(f"cannot open the Optuna storage {storage!r}: {exc}") from None
        except Exception as exc:  # noqa: BLE001 - SQLAlchemy's errors: a locked or foreign file, a lost race
            # Two processes creating one new SQLite study race on its tables ("table ... already
            # exists", "database is locked"): the loser waits and opens what the winner made.
            if attempt == _OPEN_ATTEMPTS - 1:
                raise DsmcError(f"cannot open the Optuna storage {storage!r}: {type(exc).__name__}: {exc}") \
                    from None
            time.sleep(0.2 + 0.3 * attempt)
    stored = study.user_attrs.get("dsmc_pin")
    if stored is None:
        study.set_user_attr("dsmc_pin", identity)
    elif stored != identity:
        changed = sorted(k for k in set(stored) | set(identity) if stored.get(k) != identity.get(k))
        raise DsmcError(f"study {args.study!r} in {storage} was started for another tuning (differs in: "
                        f"{', '.join(changed)}); choose another --study or --storage")
    return study


def _progress(trial_number: int, ev: Evaluation, best: float | None, stream) -> None:
    print(f"trial {trial_number}: {ev.successes}/{ev.n} successes ({100 * ev.successes / ev.n:.0f} %), "
          f"torque TV median {ev.torque_tv_median:.4g} N·m/s, worst final error median "
          f"{ev.worst_error_median:.3g}, objective {ev.objective:.6f}"
          + (f" (best so far {best:.6f})" if best is not None else ""), file=stream, flush=True)


def run(args) -> int:
    """The ``tune`` subcommand from parsed ``args`` (see :func:`add_parser`)."""
    optuna = _optuna()
    import tomli_w

    from ..atomic import atomic_write_text
    from .summary import wilson_interval

    stream = sys.stdout
    if args.trials < 1:
        raise DsmcError(f"--trials must be >= 1, got {args.trials}")
    train, hold = _split(args.train_seeds, "--train-seeds"), _split(args.holdout_seeds, "--holdout-seeds")
    if set(train) & set(hold):
        raise DsmcError(f"--train-seeds {args.train_seeds} and --holdout-seeds {args.holdout_seeds} overlap: the "
                        "held-out samples must not be trained on")
    path = Path(args.campaign)
    campaign = _campaign_for(path, max(train.stop, hold.stop))
    train_set, name, fixed = _select(campaign, args.controller, set(train))
    hold_set, _, _ = _select(campaign, args.controller, set(hold))
    space = search_space(name)
    out = Path(args.out or f"presets/{args.controller.replace('/', '-').replace(' ', '')}-{campaign.name}.toml")
    if args.storage is None:
        args.storage = f"sqlite:///{out.with_suffix('.db')}"
    if args.study is None:
        args.study = f"{args.controller}-{campaign.name}"
    identity = {"controller": args.controller, "controller_name": name, "campaign": campaign.identity_hash(),
                "train": [train.start, train.stop], "holdout": [hold.start, hold.stop], "tie_break": args.tie_break,
                "space": [[g.name, g.low, g.high, g.log] for g in space]}
    study = _open_study(optuna, args, identity)
    print(f"tuning {args.controller!r} (controller {name}) on campaign {campaign.name!r}: {len(train_set)} training "
          f"scenarios (samples {train.start}:{train.stop}), {len(hold_set)} held out ({hold.start}:{hold.stop}); "
          f"{args.sampler} sampler, seed {args.seed}; study {args.study!r} in {args.storage}", file=stream)
    print("searching " + ", ".join(f"{g.name} in [{g.low:.4g}, {g.high:.4g}]{' log' if g.log else ''}"
                                   f"{'' if g.declared else ' (from the default)'}" for g in space), file=stream)

    def done_trials() -> int:
        return len(study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,)))

    if not study.trials:
        defaults = {g.name: g.default for g in space if g.default is not None and g.low <= g.default <= g.high}
        if len(defaults) == len(space):
            study.enqueue_trial(defaults, user_attrs={"defaults": True})

    def objective(trial) -> float:
        gains = {g.name: trial.suggest_float(g.name, g.low, g.high, log=g.log) for g in space}
        try:
            ev = evaluate(train_set, name, {**fixed, **gains}, campaign, args.tie_break)
        except (ParameterError, ScenarioError) as exc:
            # gains the controller refuses together (e.g. a PID with K_d K_p <= K_i): a finished
            # trial that scores nothing, with the reason, so the budget still counts it
            trial.set_user_attr("refused", str(exc))
            print(f"trial {trial.number}: gains refused ({exc}); objective 0", file=stream, flush=True)
            return 0.0
        for k in ("n", "successes", "torque_tv_median", "worst_error_median"):
            v = getattr(ev, k)
            trial.set_user_attr(k, v if math.isfinite(v) else None)
        try:
            best = study.best_value
        except ValueError:
            best = None
        _progress(trial.number, ev, None if best is None else max(best, ev.objective), stream)
        return ev.objective

    remaining = args.trials - done_trials()
    t0 = time.perf_counter()
    if remaining > 0:
        print(f"{done_trials()} of {args.trials} trials done; running up to {remaining}", file=stream, flush=True)
        study.optimize(objective, n_trials=remaining,
                       callbacks=[optuna.study.MaxTrialsCallback(args.trials,
                                                                 states=(optuna.trial.TrialState.COMPLETE,))])
    else:
        print(f"the study holds {done_trials()} finished trials (budget {args.trials}): nothing to run", file=stream)
    accepted = [t for t in study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
                if "refused" not in t.user_attrs]
    if not accepted:
        raise DsmcError(f"every trial's gains were refused by {name!r} (the last: "
                        f"{study.trials[-1].user_attrs.get('refused')}); narrow the search ranges")
    best = max(accepted, key=lambda t: (t.value, -t.number))
    gains = {**fixed, **{g.name: float(best.params[g.name]) for g in space}}
    print(f"best: trial {best.number}, objective {best.value:.6f}, {best.user_attrs.get('successes')}/"
          f"{best.user_attrs.get('n')} training successes; gains " + ", ".join(f"{k} = {v:.6g}"
                                                                               for k, v in gains.items()),
          file=stream, flush=True)
    held = evaluate(hold_set, name, gains, campaign, args.tie_break)
    defaults = {g.name: g.default for g in space if g.default is not None}
    default_gains = {**fixed, **defaults}
    same = default_gains == gains      # the best trial is the defaults' (the study's first): one evaluation
    held_default = held if same else evaluate(hold_set, name, default_gains, campaign, args.tie_break)
    lo, hi = wilson_interval(held.successes, held.n)
    dlo, dhi = wilson_interval(held_default.successes, held_default.n)
    print(f"held out ({held.n} scenarios): tuned {held.successes}/{held.n} = {100 * held.successes / held.n:.1f} % "
          f"(95 % CI {100 * lo:.1f}-{100 * hi:.1f} %), default gains {held_default.successes}/{held_default.n} = "
          f"{100 * held_default.successes / held_default.n:.1f} % ({100 * dlo:.1f}-{100 * dhi:.1f} %)",
          file=stream, flush=True)
    tuning = {
        "study": args.study, "sampler": args.sampler, "seed": args.seed, "trials": len(study.trials),
        "budget": args.trials, "best_trial": best.number, "objective": "(successes + 1/(1 + m))/n, m = median "
        + ("torque TV (N·m/s)" if args.tie_break == "tv" else "worst final error (rad)"),
        "campaign": str(path), "campaign_identity": campaign.identity_hash(), "variant": args.controller,
        "train_samples": f"{train.start}:{train.stop}", "holdout_samples": f"{hold.start}:{hold.stop}",
        "train_successes": int(best.user_attrs.get("successes") or 0), "train_n": int(best.user_attrs.get("n") or 0),
        "holdout_successes": held.successes, "holdout_n": held.n, "holdout_ci95": [lo, hi],
        "default_holdout_successes": held_default.successes, "default_holdout_ci95": [dlo, dhi],
        "searched": {g.name: [g.low, g.high] for g in space},
    }
    if args.storage.startswith("sqlite:///"):
        tuning["storage"] = args.storage
    preset = {"controller": name,
              "description": f"{name} tuned by dsmc-pin tune on {campaign.name} (samples {train.start}:{train.stop})",
              "gains": gains, "tuning": tuning}
    atomic_write_text(out, "# written by dsmc-pin tune; name it with [controller] preset = \"...\"\n"
                      + tomli_w.dumps(preset))
    print(f"wrote {out} (in {time.perf_counter() - t0:.1f} s)", file=stream)
    return 0


def add_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``tune`` subcommand to ``subparsers`` (an ``argparse`` subparsers action)."""
    t = subparsers.add_parser("tune", help="tune a controller's gains on a campaign's scenarios (Optuna)",
                              description="Tune CONTROLLER's declared gains with Optuna on the training samples "
                                          "of a campaign (objective: the strict success rate, ties broken by "
                                          "torque TV or error), report the best trial on the held-out samples, "
                                          "and write its gains as a controller preset file.")
    t.add_argument("controller", help="a controller name, or on a paired campaign the label of one of its values")
    t.add_argument("--campaign", required=True, metavar="FILE", help="campaign .toml whose scenarios are tuned on")
    t.add_argument("--trials", required=True, type=int, metavar="N",
                   help="the study's budget of finished trials (a rerun continues until it holds N)")
    t.add_argument("--train-seeds", required=True, metavar="A:B", help="the training samples (sample indices)")
    t.add_argument("--holdout-seeds", required=True, metavar="C:D",
                   help="the held-out samples, disjoint from the training ones")
    t.add_argument("--sampler", choices=("tpe", "cmaes"), default="tpe", help="Optuna sampler (default tpe)")
    t.add_argument("--seed", type=int, default=0, help="the sampler's seed (give each process its own)")
    t.add_argument("--tie-break", choices=("tv", "error"), default="tv",
                   help="among equal success rates prefer the smaller median torque TV (default) or worst error")
    t.add_argument("--storage", metavar="URL", help="Optuna storage (default sqlite:///<preset>.db)")
    t.add_argument("--study", metavar="NAME", help="study name (default <controller>-<campaign name>)")
    t.add_argument("--out", metavar="PRESET", help="the preset file written (default presets/<controller>-<campaign>"
                                                   ".toml)")
    t.set_defaults(func=run)
    return t

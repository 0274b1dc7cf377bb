"""The `cranebench` command line: thin commands over the package's modules."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console
from rich.markup import escape

from cranebench.gl import choose_offscreen_backend

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  context_settings={"help_option_names": ["-h", "--help"]},
                  help="Sensitivity and robustness benchmarks for learned forestry-crane controllers.")
console = Console()
err = Console(stderr=True)


def _fail(message: str, code: int = 2) -> None:
    # Escaped: a message may hold brackets (pip install 'cranebench[ray]') that rich would take for markup.
    err.print(f"[bold red]error:[/] {escape(message)}", highlight=False, soft_wrap=True)
    raise typer.Exit(code)


def _check_seed(seed: int) -> None:
    if seed < 0:
        _fail(f"--seed must be an integer >= 0, got {seed}")


def _check_folder(option: str, path: Path) -> None:
    from cranebench.evaluation import EvaluationError, check_folder

    try:
        check_folder(option, path)
    except EvaluationError as exc:
        _fail(str(exc))


def _command_line() -> str:
    return " ".join(["cranebench", *map(shlex.quote, sys.argv[1:])])


@app.command()
def demo(
    episodes: Annotated[int, typer.Option(help="Episodes to run.")] = 20,
    seed: Annotated[int, typer.Option(help="Base seed; episodes are seeded as `cranebench eval scripted --seed` seeds them.")] = 0,
    profile: Annotated[str, typer.Option(help="The scripted controller's profile: reference (the tables' baseline), fast or eco (the demonstrators).")] = "reference",
) -> None:
    """Run the scripted controller on the full task and print success rate, cycle time and energy."""
    from cranebench.controllers import PROFILES
    from cranebench.demo import run_demo

    if episodes <= 0:
        _fail(f"--episodes must be a positive integer, got {episodes}")
    if profile not in PROFILES:
        _fail(f"unknown --profile {profile!r}; valid: {', '.join(PROFILES)}")
    _check_seed(seed)
    run_demo(episodes, seed, console, profile)


@app.command()
def train(
    energy: Annotated[bool, typer.Option("--energy", help="Scale the success reward inversely with q1-q4 energy.")] = False,
    seed: Annotated[int, typer.Option(help="Seed of the run.")] = 0,
    steps: Annotated[Optional[int], typer.Option(help="Total agent steps (40-ms decisions), the soup stage's included \\[default: 17,500,000, the paper's budget, or the resumed run's].")] = None,
    envs: Annotated[Optional[int], typer.Option(help="Parallel environments \\[default: 16].")] = None,
    name: Annotated[Optional[str], typer.Option(help="Folder under --policies-dir (default: A, or E with --energy).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in --policies-dir/NAME (--name is needed) from its checkpoint.")] = False,
    vec_env: Annotated[Optional[str], typer.Option(help="'inline' (envs packed into --workers slices, this process stepping one of them and a worker process each of the others, arrays through shared memory), 'shared' (as inline, every slice in a worker process), 'batched' (as shared, arrays pickled), 'dummy' (one process) or 'subproc' (a process per env) \\[default: inline].")] = None,
    workers: Annotated[Optional[int], typer.Option(help="Slices of the inline, shared and batched vec envs, one process each (inline: this one included) \\[default: 2].")] = None,
    policies_dir: Annotated[Path, typer.Option(help="Where the run's folder is written (not the shipped policies/: scripts/ship_policy.py ships a run there).")] = Path("runs"),
    seeds: Annotated[Optional[str], typer.Option(help="Several runs, one per seed, e.g. 1,2,3: named NAME-seedS.")] = None,
    backend: Annotated[str, typer.Option(help="With --seeds: 'local' (in turn) or 'ray' (parallel tasks).")] = "local",
    address: Annotated[Optional[str], typer.Option(help="Ray cluster address (default: start or join a local one).")] = None,
    config_file: Annotated[Optional[Path], typer.Option("--config", help="TOML file of training settings (fields of TrainConfig).")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="Override one setting, e.g. --set learning_rate=3e-4. Repeatable.")] = None,
    perturb: Annotated[Optional[list[str]], typer.Option("--perturb", "-p", help="Train under a perturbation, any spec eval --perturb takes (slope, slope:grade=0.25); repeat to compose. Not applied to the checkpoint evaluation.")] = None,
    randomize: Annotated[Optional[list[str]], typer.Option("--randomize", help="Draw a perturbation parameter per episode, uniformly in a range (domain randomization): KIND.PARAM=LO:HI or KIND:PARAM=LO:HI, e.g. position-noise:radius_m=0:0.16. Repeatable. Not applied to the checkpoint evaluation.")] = None,
    tensorboard: Annotated[Optional[Path], typer.Option(help="Also write SB3's logger (PPO's losses, KL, entropy, explained variance, clip fraction) as TensorBoard events under DIR/NAME; sb3_log.csv in the run folder always has them.")] = None,
) -> None:
    """Train a PPO policy with the paper's curriculum and settings (sec. III-C, III-D).

    A run of more than 10M steps (`--set soup_from`) trains through the curriculum to there, and on until it has trained 1M steps on the last lesson (`--set soup_settle`), then its soup stage fine-tunes those weights six ways (7.05M steps) and averages them into NAME/soup/, the run's policy; `--set soup_from=0` trains to --steps without it.
    """
    import dataclasses

    from cranebench.training import (
        EXECUTION_SETTINGS,
        OUTPUT_SETTINGS,
        TAIL_SETTINGS,
        RunFinished,
        TrainConfig,
        config_with_overrides,
        saved_config,
    )
    from cranebench.training import train as run_training

    _check_seed(seed)
    _check_folder("--policies-dir", policies_dir)
    from cranebench.policies import PACKAGE_POLICIES_DIR

    if policies_dir.resolve() == PACKAGE_POLICIES_DIR.resolve():
        _fail(f"--policies-dir {policies_dir} holds the shipped policies, which no command writes; train into runs/ "
              "(the default) or another folder, and ship a finished run with scripts/ship_policy.py")
    if resume and name is None:
        _fail("--resume needs --name NAME, the run to continue (a folder under --policies-dir); "
              "a resume never defaults to a shipped policy")
    if resume and (perturb or randomize):
        _fail("--resume continues a run under the perturbations it was started with; --perturb and --randomize apply to a new run")
    run_name = name or ("E" if energy else "A")
    try:
        if resume:
            saved = saved_config(policies_dir / run_name)
            changed = {"vec_env": vec_env, "workers": workers, "tensorboard": str(tensorboard) if tensorboard else None}
            config = dataclasses.replace(saved, steps=steps if steps is not None else saved.steps,
                                         **{k: v for k, v in changed.items() if v is not None})
            config = config_with_overrides(config, config_file, set_ or [])
            # TAIL_SETTINGS may change before the step where they act; `train` refuses the rest.
            free = (*EXECUTION_SETTINGS, *OUTPUT_SETTINGS)
            fixed = [f.name for f in dataclasses.fields(config) if f.name not in (*free, *TAIL_SETTINGS, "steps")
                     and getattr(config, f.name) != getattr(saved, f.name)]
            if fixed or envs is not None or energy or seed:
                what = ", ".join(fixed or ["--envs" if envs is not None else "--energy" if energy else "--seed"])
                raise ValueError(f"--resume continues a run with the settings it was started with; it cannot change "
                                 f"{what} (a resume may change {', '.join(free)} and --steps, and "
                                 f"{', '.join(TAIL_SETTINGS)} before the step where they act)")
        else:
            given = {"steps": steps, "n_envs": envs, "vec_env": vec_env, "workers": workers}
            config = TrainConfig(name=run_name, energy=energy, seed=seed,
                                 **{k: v for k, v in given.items() if v is not None})
            config = config_with_overrides(config, config_file, set_ or [])
            if tensorboard:
                config = dataclasses.replace(config, tensorboard=str(tensorboard))
            if perturb:
                config = dataclasses.replace(config, perturb=tuple(perturb))
            if randomize:
                config = dataclasses.replace(config, randomize=tuple(randomize))
        config.validate()
        if seeds is not None:
            try:
                seed_list = [int(x) for x in seeds.split(",") if x.strip()]
            except ValueError:
                raise ValueError(f"--seeds must be integers separated by commas, e.g. 1,2,3; got {seeds!r}") from None
            if not seed_list:
                raise ValueError("--seeds needs at least one seed, e.g. 1,2,3")
            from cranebench.training import train_seeds

            if backend == "ray":
                from cranebench.evaluation import require_ray

                require_ray()
            from cranebench.soup import SOUP_DIR

            for out in train_seeds(config, seed_list, policies_dir, backend, address, _command_line()):
                console.print(f"policy written to {out / SOUP_DIR if config.souped else out}")
            return
        if backend != "local":
            raise ValueError("--backend ray applies to several seeds: pass --seeds 1,2,3")
        out = run_training(config, policies_dir=policies_dir, resume=resume, command=_command_line())
        if config.souped:
            from cranebench.soup import SOUP_DIR

            out = out / SOUP_DIR  # the run's policy: its soup stage's average
    except RunFinished as exc:
        console.print(str(exc), markup=False, highlight=False, soft_wrap=True)
        return
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        err.print(f"interrupted: checkpoint written to {policies_dir / config.name}; continue with --resume")
        raise typer.Exit(130)
    console.print(f"policy written to {out}")


@app.command("eval")
def eval_(
    policy: Annotated[str, typer.Argument(help="scripted, random, a name in policies/, or a path to a saved SB3 policy; append +sampled (A+sampled) to act with actions sampled from its Gaussian, seeded by the episode, as ML-Agents (the paper's toolkit) ran policies.")],
    perturb: Annotated[Optional[list[str]], typer.Option("--perturb", "-p", help="Preset or kind, with optional parameters: slope, slope:grade=0.25. Repeat to compose.")] = None,
    sweep: Annotated[Optional[str], typer.Option(help="One parameter over values, e.g. slope:grade=0,0.05,...,0.3; one evaluation per value.")] = None,
    episodes: Annotated[int, typer.Option(help="Episodes per condition.")] = 1000,
    seed: Annotated[int, typer.Option(help="Base seed; episode i is seeded from (seed, i).")] = 0,
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
    batch: Annotated[int, typer.Option(help="Environments stepped together in each worker.")] = 8,
    trajectories: Annotated[int, typer.Option(help="Keep boom-tip traces of this many episodes.")] = 5,
    results: Annotated[Path, typer.Option(help="Results store.")] = Path("results"),
    backend: Annotated[str, typer.Option(help="'local' (worker processes) or 'ray' (chunks of episodes as Ray tasks).")] = "local",
    address: Annotated[Optional[str], typer.Option(help="Ray cluster address (default: start or join a local one).")] = None,
) -> None:
    """Evaluate POLICY over many seeded episodes under a perturbation and keep every episode's record."""
    from cranebench.evaluation import EvalConfig, EvaluationError
    from cranebench.perturbations import PerturbationError, parse_spec, parse_sweep
    from cranebench.policies import PolicyError, resolve

    specs = list(perturb or [])
    try:
        resolve(policy)
        for spec in specs:
            parse_spec(spec)
        conditions = [tuple(specs)]
        if sweep:
            name, param, values = parse_sweep(sweep)
            if len(values) < 2:
                raise PerturbationError(
                    f"--sweep {sweep!r} gives a single value ({', '.join(f'{v:g}' for v in values)}); a sweep needs "
                    "two or more, e.g. slope:grade=0,0.05,...,0.3 (in a,b,...,z, z lies at or beyond b); "
                    "for one value use --perturb")
            conditions = [tuple(specs) + (f"{name}:{param}={v}",) for v in values]
            for c in conditions:
                parse_spec(c[-1])
        configs = [EvalConfig(policy=policy, perturb=cond, episodes=episodes, seed=seed, workers=workers,
                              batch=batch, trajectories=trajectories, results_dir=str(results),
                              backend=backend, address=address) for cond in conditions]
        for config in configs:
            config.validate()
        if len(configs) == 1:
            _print_summary(configs[0], _run_eval(configs[0]))
        else:  # a sweep: its points as one stream through one pool of workers
            _run_evals(configs)
    except (PerturbationError, PolicyError, EvaluationError) as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        err.print("interrupted: every finished episode is kept; run the same command to continue")
        raise typer.Exit(130)


def _run_eval(config):
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from cranebench.evaluation import run_evaluation

    label = _label(config)
    with Progress(TextColumn(f"[bold]{config.policy}[/] {label}"), BarColumn(),
                  TextColumn("{task.completed}/{task.total} episodes"),
                  TextColumn("success {task.fields[rate]:.1%}"), TextColumn("{task.fields[eps]:.1f} ep/s"),
                  TimeRemainingColumn(), console=err, transient=False) as bar:
        task = bar.add_task("eval", total=config.episodes, rate=0.0, eps=0.0)
        start = {}

        def update(done, total, successes, elapsed):
            start.setdefault("done", done)
            new = done - start["done"]
            bar.update(task, completed=done, rate=successes / done if done else 0.0,
                       eps=new / elapsed if elapsed > 0 else 0.0)

        return run_evaluation(config, progress=update, command=_command_line())


def _label(config) -> str:
    return " + ".join([*config.perturb, *([config.design.key] if config.design is not None else [])]) or "nominal"


def _run_evals(configs):
    """Several evaluations as one stream (`run_evaluations`) through one warm pool of workers: a
    progress bar for each running evaluation, and its summary as soon as it (and those before it)
    finished."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from cranebench.evaluation import run_evaluations, worker_pool

    with Progress(TextColumn("{task.description}"), BarColumn(),
                  TextColumn("{task.completed}/{task.total} episodes"),
                  TextColumn("success {task.fields[rate]:.1%}"), TextColumn("{task.fields[eps]:.1f} ep/s"),
                  TimeRemainingColumn(), console=err, transient=False) as bar:
        tasks: dict[int, int] = {}
        first: dict[int, int] = {}

        def update(i, done, total, successes, elapsed):
            if i not in tasks:
                tasks[i] = bar.add_task(f"[bold]{escape(configs[i].policy)}[/] {escape(_label(configs[i]))}",
                                        total=total, rate=0.0, eps=0.0)
                first[i] = done
            bar.update(tasks[i], completed=done, rate=successes / done if done else 0.0,
                       eps=(done - first[i]) / elapsed if elapsed > 0 else 0.0)

        def finished(i, frame):
            if i in tasks:
                bar.remove_task(tasks.pop(i))
            _print_summary(configs[i], frame)

        with worker_pool(max(c.workers for c in configs)):
            return run_evaluations(configs, progress=update, on_result=finished, command=_command_line())


def _print_summary(config, frame) -> None:
    from rich.table import Table

    s = frame.attrs["summary"]
    lo, hi = s["success_ci95"]
    table = Table(title=f"{config.policy} | {' + '.join(config.perturb) or 'nominal'} | seed {config.seed}")
    for col in ("episodes", "success (95% CI)", "cycle time mean / median (s)", "q1-q4 energy (kJ)", "retention (95% CI)"):
        table.add_column(col)
    ret = "-"
    if "retention" in s and s["retention"] == s["retention"]:
        rl, rh = s["retention_ci95"]
        ret = f"{s['retention']:.1%} ({rl:.1%}-{rh:.1%})"
    table.add_row(str(s["episodes"]), f"{s['success_rate']:.1%} ({lo:.1%}-{hi:.1%})",
                  f"{s['cycle_time_mean_s']:.2f} / {s['cycle_time_median_s']:.2f}",
                  f"{s['energy_q1_q4_mean_J'] / 1e3:.1f}", ret)
    console.print(table)
    if frame.attrs.get("from_store"):
        console.print(f"answered from the store, which holds {frame.attrs['stored_episodes']} episodes of this "
                      f"condition: the first {s['episodes']} are shown, the stored files are unchanged",
                      highlight=False, soft_wrap=True)
    console.print(f"records: {frame.attrs['dir']}")


@app.command()
def sensitivity(
    policy: Annotated[str, typer.Argument(help="scripted, random, a name in policies/, or a path to a saved SB3 policy; append +sampled (A+sampled) to act with actions sampled from its Gaussian, seeded by the episode, as ML-Agents (the paper's toolkit) ran policies.")],
    param: Annotated[Optional[list[str]], typer.Option("--param", help="KIND.PARAM=LO:HI, a parameter of a perturbation kind and its range, e.g. slope.grade=0:0.3. Repeat for each parameter.")] = None,
    method: Annotated[str, typer.Option(help="'sobol' (Saltelli's scheme, first-order and total indices) or 'morris' (elementary effects, a cheap screening).")] = "sobol",
    n: Annotated[int, typer.Option("--n", help="Base samples (sobol, a power of 2: N x (parameters + 2) episodes) or trajectories (morris: N x (parameters + 1) episodes).")] = 64,
    levels: Annotated[int, typer.Option(help="Grid levels of a Morris design.")] = 4,
    perturb: Annotated[Optional[list[str]], typer.Option("--perturb", "-p", help="Fixed perturbations under the design, as for eval; a design parameter of the same kind changes it.")] = None,
    seed: Annotated[int, typer.Option(help="Seed of the sampler and base seed of the episodes: the episodes of block b of the design (a Saltelli base sample, a Morris trajectory) are seeded from (seed, b) as eval seeds its episode b.")] = 0,
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
    batch: Annotated[int, typer.Option(help="Environments stepped together in each worker.")] = 8,
    results: Annotated[Path, typer.Option(help="Results store.")] = Path("results"),
    backend: Annotated[str, typer.Option(help="'local' (worker processes) or 'ray'.")] = "local",
    address: Annotated[Optional[str], typer.Option(help="Ray cluster address (default: start or join a local one).")] = None,
) -> None:
    """Global sensitivity of POLICY: Sobol indices (or Morris screening) of success, cycle time and energy over a box of perturbation parameters."""
    from cranebench.evaluation import EvaluationError
    from cranebench.perturbations import PerturbationError
    from cranebench.policies import PolicyError, resolve
    from cranebench.sensitivity import finish, sensitivity_config, tables

    _check_seed(seed)
    try:
        resolve(policy)
        config = sensitivity_config(policy, param or [], method, n, seed, levels, tuple(perturb or []), results,
                                    workers, batch, backend, address)
        frame = _run_eval(config)
        analysis = finish(frame)
    except (PerturbationError, PolicyError, EvaluationError) as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        err.print("interrupted: every finished episode is kept; run the same command to continue")
        raise typer.Exit(130)
    s = frame.attrs["summary"]
    lo, hi = s["success_ci95"]
    title = f"{policy} | {' + '.join([*config.perturb, config.design.key])} | seed {seed}"
    console.print(f"{title}: {s['episodes']} episodes, success {s['success_rate']:.1%} ({lo:.1%}-{hi:.1%})",
                  highlight=False, soft_wrap=True, markup=False)
    for table in tables(analysis, f"{method} indices"):
        console.print(table)
    if frame.attrs.get("from_store"):
        console.print(f"answered from the store, which holds {frame.attrs['stored_episodes']} episodes of this design: "
                      f"the first {s['episodes']} are analysed, the stored files are unchanged",
                      highlight=False, soft_wrap=True)
    else:
        console.print(f"analysis: {Path(frame.attrs['dir']) / 'sensitivity.json'}", highlight=False, soft_wrap=True)
    console.print(f"records: {frame.attrs['dir']}", highlight=False, soft_wrap=True)


@app.command("worst-case")
def worst_case(
    policy: Annotated[str, typer.Argument(help="scripted, random, a name in policies/, or a path to a saved SB3 policy; append +sampled (A+sampled) to act with actions sampled from its Gaussian, seeded by the episode, as ML-Agents (the paper's toolkit) ran policies.")],
    param: Annotated[Optional[list[str]], typer.Option("--param", help="KIND.PARAM=LO:HI, the box to search, as for sensitivity. Repeat for each parameter.")] = None,
    budget: Annotated[int, typer.Option(help="Candidate parameter vectors to evaluate at most (CMA-ES rounds up to whole generations).")] = 64,
    episodes: Annotated[int, typer.Option(help="Episodes per candidate, the same seeds for every candidate.")] = 20,
    method: Annotated[str, typer.Option(help="'auto' (a grid for one or two parameters, else CMA-ES), 'cma' or 'grid'.")] = "auto",
    popsize: Annotated[Optional[int], typer.Option(help="CMA-ES population \\[default: 4 + 3 ln(parameters)].")] = None,
    confirm: Annotated[int, typer.Option(help="Evaluate the worst point on this many fresh episodes (base seed + 1) afterwards.")] = 0,
    perturb: Annotated[Optional[list[str]], typer.Option("--perturb", "-p", help="Fixed perturbations under the search, as for eval.")] = None,
    seed: Annotated[int, typer.Option(help="Base seed of the episodes (candidate episode j is seeded from (seed, j)) and of CMA-ES.")] = 0,
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
    batch: Annotated[int, typer.Option(help="Environments stepped together in each worker.")] = 8,
    results: Annotated[Path, typer.Option(help="Results store.")] = Path("results"),
    backend: Annotated[str, typer.Option(help="'local' (worker processes) or 'ray'.")] = "local",
    address: Annotated[Optional[str], typer.Option(help="Ray cluster address (default: start or join a local one).")] = None,
) -> None:
    """Search a box of perturbation parameters for the point where POLICY succeeds least (CMA-ES or a grid)."""

    from rich.table import Table

    from cranebench.evaluation import EvalConfig, EvaluationError, run_evaluation
    from cranebench.perturbations import PerturbationError
    from cranebench.policies import PolicyError, resolve
    from cranebench.worstcase import search_config
    from cranebench.worstcase import worst_case as run_search

    _check_seed(seed)
    if confirm < 0:
        _fail(f"--confirm must be an integer >= 0, got {confirm}")
    try:
        resolve(policy)
        config, budget = search_config(policy, param or [], budget, episodes, seed, method, popsize,
                                       tuple(perturb or []), results, workers, batch, backend, address)

        def report(done, total, worst):
            err.print(f"{done}/{total} candidates: worst so far {int(worst['successes'])}/{int(worst['episodes'])} "
                      f"successes", highlight=False, soft_wrap=True)

        from cranebench.evaluation import worker_pool

        with worker_pool(workers):  # the generations, one after another, in the same warm workers
            table, result = run_search(config, budget, run=lambda c: run_evaluation(c, command=_command_line()),
                                       on_generation=report)
            confirmed = None
            if confirm:
                check = EvalConfig(policy=policy, perturb=tuple(result["worst"]["perturb"]), episodes=confirm,
                                   seed=seed + 1, workers=workers, batch=batch, trajectories=0,
                                   results_dir=str(results), backend=backend, address=address)
                confirmed = _run_eval(check)
    except (PerturbationError, PolicyError, EvaluationError) as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        err.print("interrupted: every finished episode is kept; run the same command to continue")
        raise typer.Exit(130)
    w = result["worst"]
    names = result["params"]
    shown = Table(title=f"{policy} | worst cases of {result['candidates']} candidates ({result['method']}, "
                        f"{result['episodes_per_candidate']} episodes each) | seed {seed}", caption=result["stopped"])
    for col in ("candidate", *names, "success (95% CI)", "cycle time (s)"):
        shown.add_column(col, justify="right")
    for _, row in table.sort_values(["fitness", "candidate"]).head(5).iterrows():
        ct = row["cycle_time_mean_s"]
        shown.add_row(str(int(row["candidate"])), *(f"{p.value(row[p.name]):.4g}" for p in config.design.params),
                      f"{int(row['successes'])}/{int(row['episodes'])}: {row['success_rate']:.0%} "
                      f"({row['success_ci95_low']:.0%}-{row['success_ci95_high']:.0%})",
                      "-" if ct != ct else f"{ct:.2f}")
    console.print(shown)
    lo, hi = w["success_ci95"]
    console.print(f"worst point: {', '.join(f'{n}={v:.4g}' for n, v in w['applied'].items())}: success "
                  f"{w['success_rate']:.1%} ({lo:.1%}-{hi:.1%}) over its {w['episodes']} episodes (biased low: "
                  "chosen on them)", highlight=False, soft_wrap=True, markup=False)
    if confirmed is not None:
        s = confirmed.attrs["summary"]
        clo, chi = s["success_ci95"]
        console.print(f"confirmed on {s['episodes']} fresh episodes (seed {seed + 1}): success {s['success_rate']:.1%} "
                      f"({clo:.1%}-{chi:.1%}); records: {confirmed.attrs['dir']}", highlight=False, soft_wrap=True,
                      markup=False)
    else:
        import shlex

        flags = " ".join(f"--perturb {shlex.quote(spec)}" for spec in w["perturb"])
        console.print(f"confirm on fresh seeds: cranebench eval {policy} {flags} --seed {seed + 1} --episodes 200",
                      highlight=False, soft_wrap=True, markup=False)
    if not table.attrs.get("from_store"):
        console.print(f"search: {Path(table.attrs['dir']) / 'worst_case.json'}", highlight=False, soft_wrap=True)
    console.print(f"records: {table.attrs['dir']}", highlight=False, soft_wrap=True)


@app.command("perturbations")
def list_perturbations() -> None:
    """List perturbation presets and kinds with their parameters."""
    import dataclasses

    from rich.table import Table

    from cranebench.perturbations import (
        KINDS,
        scan_presets,
    )

    found, sweeps, broken = scan_presets()
    table = Table(title="Presets (perturbations/*.toml)")
    table.add_column("preset")
    table.add_column("applies")
    table.add_column("description")
    for name, preset in found.items():
        table.add_row(name, " + ".join(p.spec_string() for p in preset.perturbations) or "-", preset.description)
    console.print(table)
    kinds = Table(title="Kinds (use as --perturb KIND:param=value,...)")
    kinds.add_column("kind")
    kinds.add_column("parameters (default)")
    kinds.add_column("what it does")
    for kind, cls in KINDS.items():
        params = ", ".join(f"{f.name}={f.default}" for f in dataclasses.fields(cls))
        kinds.add_row(kind, params, cls.summary)
    console.print(kinds)
    if sweeps:
        table = Table(title="Sweep presets (use as --sweep NAME)")
        for col in ("sweep", "perturbation", "parameter", "values", "description"):
            table.add_column(col)
        for name, (pert, param, values, description) in sweeps.items():
            table.add_row(name, pert, param, ", ".join(f"{v:g}" for v in values), description)
        console.print(table)
    for message in broken.values():
        err.print(f"[yellow]skipped a malformed preset:[/] {escape(message)}", highlight=False, soft_wrap=True)


PAPER_PRESETS = ("nominal", "dynamic-vehicle", "slope", "position-noise-1r", "position-noise-2r",
                 "orientation-noise", "mass")
SUITE_SWEEPS = ("slope-sweep", "position-noise-sweep")  # the report's robustness curves


@app.command()
def report(
    results: Annotated[Path, typer.Option(help="Results store to report on.")] = Path("results"),
    out: Annotated[Path, typer.Option(help="Output folder.")] = Path("reports/latest"),
    format: Annotated[str, typer.Option("--format", help="md, pdf, html, both (md and pdf) or all (md, pdf and html).")] = "all",
    reference: Annotated[Optional[str], typer.Option(help="Policy that energies are relative to, one in the store \\[default: A, or the first trained policy].")] = None,
    policies_dir: Annotated[Path, typer.Option(help="Where the policies' training logs are.")] = Path("policies"),
) -> None:
    """Write report.md, report.pdf and figures/ from the results store and the training logs."""
    choose_offscreen_backend()  # before anything imports MuJoCo
    _check_folder("--results", results)
    _check_folder("--out", out)
    if reference is not None:
        found = results.glob("*/*/seed*/episodes.parquet") if results.is_dir() else []
        stored = sorted({p.parents[2].name for p in found})
        if stored and reference not in stored:
            _fail(f"--reference {reference!r} has no evaluation in {results}; valid: {', '.join(stored)}")
    from cranebench.report import ReportError, build_report

    try:
        written = build_report(results, out, fmt=format, reference=reference or "A", policies_dir=policies_dir)
    except ReportError as exc:
        _fail(str(exc))
    for path in written.values():
        console.print(f"wrote {path}")


@app.command()
def compare(
    a: Annotated[str, typer.Argument(help="Policy A, the baseline: any POLICY that eval takes (a name, a folder, a checkpoint .zip).")],
    b: Annotated[str, typer.Argument(help="Policy B, tested against A.")],
    perturb: Annotated[Optional[list[str]], typer.Option("--perturb", "-p", help="Compare this one condition (repeat to compose, as for eval) instead of every stored one.")] = None,
    results: Annotated[Path, typer.Option(help="Results store.")] = Path("results"),
    seed: Annotated[int, typer.Option(help="Base seed of the evaluations; their episodes pair up by seed.")] = 0,
    out: Annotated[Optional[Path], typer.Option(help="Also write the table as Markdown to this file.")] = None,
) -> None:
    """Compare B with A cell by cell over shared episode seeds: success, McNemar p, cycle time and energy, and where B is worse."""
    from cranebench.compare import CompareError, caption, rich_table, to_markdown
    from cranebench.compare import compare as run_compare

    _check_seed(seed)
    if out is not None:
        if out.is_dir():
            _fail(f"--out {out} is a folder; give a file, e.g. {out / 'compare.md'}")
        above = next((q for q in out.parents if q.exists()), None)
        if above is not None and not above.is_dir():
            _fail(f"--out {out} lies under {above}, a file, not a folder; give a file in a folder")
    try:
        comparison = run_compare(a, b, results, seed, tuple(perturb or ()))
    except CompareError as exc:
        _fail(str(exc))
    console.print(rich_table(comparison))
    for line in caption(comparison):
        console.print(line, highlight=False, soft_wrap=True, markup=False)
    if out is not None:
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(to_markdown(comparison))
        console.print(f"wrote {out}", highlight=False, soft_wrap=True, markup=False)


@app.command()
def curves(
    runs: Annotated[list[Path], typer.Argument(help="Training run folders, each with train_log.csv (e.g. policies/A-seed1).")],
    out: Annotated[Path, typer.Option(help="Output PNG.")] = Path("learning_curves.png"),
) -> None:
    """Plot success rate and curriculum plane height against steps for training runs."""
    from cranebench.report import fig_learning_runs

    missing = [str(r) for r in runs if not (r / "train_log.csv").exists()]
    if missing:
        _fail(f"no train_log.csv in {', '.join(missing)}; give training run folders such as policies/A-seed1")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig_learning_runs(runs, out)
    console.print(f"wrote {out}")


@app.command()
def suite(
    episodes: Annotated[int, typer.Option(help="Episodes per policy and condition (1000 is paper grade).")] = 100,
    sweep_episodes: Annotated[int, typer.Option(help="Episodes per point of the slope and position-noise sweeps (0: no sweeps).")] = 50,
    seed: Annotated[int, typer.Option(help="Base seed, shared by every condition (paired episodes).")] = 0,
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
    results: Annotated[Path, typer.Option(help="Results store.")] = Path("results"),
    out: Annotated[Path, typer.Option(help="Report folder.")] = Path("reports/suite"),
    policies_dir: Annotated[Path, typer.Option(help="Shipped policies.")] = Path("policies"),
    backend: Annotated[str, typer.Option(help="'local' or 'ray'.")] = "local",
    address: Annotated[Optional[str], typer.Option(help="Ray cluster address.")] = None,
) -> None:
    """The whole benchmark: every shipped policy and the scripted baseline under every paper preset and along
    the slope and position-noise sweeps, then the report."""
    choose_offscreen_backend()  # before anything imports MuJoCo
    from cranebench.evaluation import EvalConfig, EvaluationError
    from cranebench.perturbations import PerturbationError, parse_sweep
    from cranebench.policies import PolicyError
    from cranebench.report import ReportError, build_report

    if episodes <= 0:
        _fail(f"--episodes must be a positive integer, got {episodes}")
    if sweep_episodes < 0:
        _fail(f"--sweep-episodes must be 0 (no sweeps) or a positive integer, got {sweep_episodes}")
    _check_seed(seed)
    _check_folder("--results", results)
    _check_folder("--out", out)
    shipped = sorted(p.name for p in policies_dir.glob("*") if (p / "model.zip").exists()) if policies_dir.is_dir() else []
    policies = [str(policies_dir / name) for name in shipped] + ["scripted"]
    console.print(f"suite: {', '.join(shipped + ['scripted'])} (from {policies_dir}/), {len(PAPER_PRESETS)} presets "
                  f"x {episodes} episodes" + (f", sweeps x {sweep_episodes}" if sweep_episodes else ""),
                  markup=False, highlight=False, soft_wrap=True)
    try:
        cells = [(() if preset == "nominal" else (preset,), episodes) for preset in PAPER_PRESETS]
        for sweep in SUITE_SWEEPS if sweep_episodes else ():
            name, param, values = parse_sweep(sweep)
            cells += [((f"{name}:{param}={v}",), sweep_episodes) for v in values]
        # Condition by condition, every policy in turn (the nominal ones first, as retention needs):
        # one stream through one pool of workers that load each policy once and reuse a
        # condition's envs from one policy to the next.
        _run_evals([EvalConfig(policy=policy, perturb=perturb, episodes=n, seed=seed, workers=workers,
                               results_dir=str(results), backend=backend, address=address)
                    for perturb, n in cells for policy in policies])
        written = build_report(results, out, policies_dir=policies_dir)
    except (PerturbationError, PolicyError, EvaluationError, ReportError) as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        err.print("interrupted: every finished episode is kept; run the same command to continue")
        raise typer.Exit(130)
    for path in written.values():
        console.print(f"wrote {path}")


@app.command()
def render(
    policy: Annotated[str, typer.Argument(help="scripted, random, a name in policies/, or a path.")],
    perturb: Annotated[Optional[list[str]], typer.Option("--perturb", "-p", help="Perturbations, as for eval.")] = None,
    episodes: Annotated[int, typer.Option(help="Episodes in the clip.")] = 1,
    seed: Annotated[int, typer.Option(help="Base seed; episode i is seeded from (seed, i) as in eval.")] = 0,
    out: Annotated[Path, typer.Option(help="Output GIF.")] = Path("render.gif"),
    fps: Annotated[int, typer.Option(help="Frames per second of the clip (simulation runs at 25 decisions/s).")] = 12,
    width: Annotated[int, typer.Option(help="Frame width in pixels.")] = 480,
    height: Annotated[int, typer.Option(help="Frame height in pixels.")] = 360,
) -> None:
    """Write a GIF of POLICY's episodes, rendered offscreen."""
    choose_offscreen_backend()
    from cranebench.perturbations import PerturbationError, parse_spec
    from cranebench.policies import PolicyError
    from cranebench.render import render_gif

    for name, value in (("episodes", episodes), ("fps", fps), ("width", width), ("height", height)):
        if value <= 0:
            _fail(f"--{name} must be a positive integer, got {value}")
    _check_seed(seed)
    try:
        perturbations = tuple(p for spec in (perturb or []) for p in parse_spec(spec))
        outcomes = render_gif(policy, perturbations, episodes, seed, out, fps, width, height)
    except (PerturbationError, PolicyError) as exc:
        _fail(str(exc))
    console.print(f"wrote {out}: {', '.join(outcomes)}")


@app.command()
def clusters(
    policy: Annotated[str, typer.Argument(help="The policy's name in the results store.")],
    results: Annotated[Path, typer.Option(help="Results store.")] = Path("results"),
    design: Annotated[Optional[str], typer.Option(help="Only this design (its condition folder, design-...); default: every design and sweep of POLICY.")] = None,
    bins: Annotated[int, typer.Option(help="Quantile bins per parameter (a parameter with fewer values gets one per value).")] = 4,
    min_count: Annotated[int, typer.Option(help="Fewest episodes a bin or cell needs to be tested.")] = 10,
    alpha: Annotated[float, typer.Option(help="Family-wise level of the Holm-corrected Fisher tests.")] = 0.05,
) -> None:
    """Failure clusters: the regions of one or two parameters of a design or sweep where failures concentrate."""
    from rich.table import Table

    from cranebench.clusters import HEADER, ClusterError, caption, find_clusters, rows, store_sources

    try:
        found = [(s, find_clusters(s.frame, list(s.params), bins, min_count, alpha)) for s in store_sources(results, policy, design)]
    except ClusterError as exc:
        _fail(str(exc))
    for source, result in found:
        table = Table(title=f"{policy} | {source.name} | seed {source.seed}")
        for h in HEADER:
            table.add_column(h)
        for row in rows(result):
            table.add_row(*row)
        console.print(table)
        if not result.clusters:
            console.print("no failure cluster at the corrected level", highlight=False)
        console.print(caption(result), highlight=False, soft_wrap=True, markup=False)


@app.command()
def probe(
    policy: Annotated[str, typer.Argument(help="scripted, random, a name in policies/, a path to a saved SB3 policy, or package.module:Controller.")],
    offsets: Annotated[Optional[str], typer.Option(help="Offsets in levels of each channel's unit (1 cm on the log's position; see cranebench.probe), comma-separated \\[default: -5,-2,2,5].")] = None,
    channels: Annotated[Optional[str], typer.Option(help="Only these channels, comma-separated (log_x, log_y, log_z, log_yaw, q1..q6, dq1..dq6, f1..f6) \\[default: all].")] = None,
    episodes: Annotated[int, typer.Option(help="Episodes per cell (the nominal one included).")] = 50,
    seed: Annotated[int, typer.Option(help="Base seed; episode i of every cell is seeded from (seed, i), so the cells pair with the nominal run.")] = 0,
    workers: Annotated[int, typer.Option(help="Worker processes.")] = 2,
    batch: Annotated[int, typer.Option(help="Environments stepped together in each worker.")] = 8,
    results: Annotated[Path, typer.Option(help="Results store.")] = Path("results"),
    out: Annotated[Optional[Path], typer.Option(help="Heat map (PNG), with the result beside it as JSON \\[default: probe-NAME.png].")] = None,
    top: Annotated[int, typer.Option(help="Channels shown in the table of the most sensitive.")] = 8,
) -> None:
    """Input probes: success of POLICY under a fixed offset on each observation channel in turn, as a heat map, and its most sensitive channels."""
    from rich.table import Table

    from cranebench.evaluation import EvalConfig, EvaluationError
    from cranebench.perturbations import PerturbationError
    from cranebench.policies import PolicyError, resolve
    from cranebench.probe import ProbeError, parse_levels, select_channels, write
    from cranebench.probe import probe as run_probe

    _check_seed(seed)
    if top < 1:
        _fail(f"--top must be a positive integer, got {top}")
    try:
        ref = resolve(policy)
        levels = parse_levels(offsets)
        chans = select_channels([c.strip() for c in channels.split(",") if c.strip()] if channels else None)

        def make_config(perturb):
            # The nominal cell keeps eval's traces (the report's grasp sequence reads them); probes need none.
            config = EvalConfig(policy=policy, perturb=perturb, episodes=episodes, seed=seed, workers=workers,
                                batch=batch, trajectories=0 if perturb else 5, results_dir=str(results))
            config.validate()
            return config

        def on_cell(ch, level, cell):
            lo, hi = cell["success_ci95"]
            err.print(f"{ch.name} {ch.offset_label(level)}: {cell['successes']}/{cell['episodes']} "
                      f"({lo:.0%}-{hi:.0%})", highlight=False, soft_wrap=True, markup=False)

        from cranebench.evaluation import worker_pool

        with worker_pool(workers):  # the cells, one after another, in the same warm workers
            result = run_probe(policy, chans, levels, make_config, _run_eval, on_cell)
        result["command"] = _command_line()
        png, js = write(result, out or Path(f"probe-{ref.name}.png"))
    except (PerturbationError, PolicyError, EvaluationError, ProbeError) as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        err.print("interrupted: every finished episode is kept; run the same command to continue")
        raise typer.Exit(130)
    nom = result["nominal"]
    lo, hi = nom["success_ci95"]
    table = Table(title=f"{policy} | most sensitive inputs | {episodes} episodes a cell, seed {seed}",
                  caption=f"nominal {nom['successes']}/{nom['episodes']} ({lo:.0%}-{hi:.0%}); success: Wilson 95% "
                          "interval; drop: nominal minus probed, paired by seed (Tango score 95% interval)")
    for col in ("rank", "channel", "worst offset", "success (95% CI)", "drop (95% CI)", "mean drop"):
        table.add_column(col, justify="right")
    for i, row in enumerate(result["ranking"][:top], 1):
        w = row["worst"]
        slo, shi = w["success_ci95"]
        dlo, dhi = w["drop_ci95"]
        table.add_row(str(i), row["channel"], w["offset_label"],
                      f"{w['successes']}/{w['episodes']} ({slo:.0%}-{shi:.0%})",
                      f"{w['drop']:+.0%} ({dlo:+.0%} to {dhi:+.0%})", f"{row['mean_drop']:+.0%}")
    console.print(table)
    console.print(f"heat map: {png}; result: {js}", highlight=False, soft_wrap=True, markup=False)


def main() -> None:
    app()


if __name__ == "__main__":
    main()

"""The `cranebench` command line: thin commands over the package's modules."""

from __future__ import annotations

import shlex
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer
from rich.console import Console

app = typer.Typer(add_completion=False, no_args_is_help=True,
                  context_settings={"help_option_names": ["-h", "--help"]},
                  help="Sensitivity and robustness benchmarks for learned forestry-crane controllers.")
console = Console()
err = Console(stderr=True)


def _fail(message: str, code: int = 2) -> None:
    err.print(f"[bold red]error:[/] {message}", highlight=False)
    raise typer.Exit(code)


def _command_line() -> str:
    return " ".join(["cranebench", *map(shlex.quote, sys.argv[1:])])


@app.command()
def demo(
    episodes: Annotated[int, typer.Option(help="Episodes to run.")] = 20,
    seed: Annotated[int, typer.Option(help="Seed of the first episode; episode i uses seed + i.")] = 0,
) -> None:
    """Run the scripted controller on the full task and print success rate, cycle time and energy."""
    from cranebench.demo import run_demo

    if episodes <= 0:
        _fail(f"--episodes must be a positive integer, got {episodes}")
    run_demo(episodes, seed, console)


@app.command()
def train(
    energy: Annotated[bool, typer.Option("--energy", help="Scale the success reward inversely with q1-q4 energy.")] = False,
    seed: Annotated[int, typer.Option(help="Seed of the run.")] = 0,
    steps: Annotated[int, typer.Option(help="Total agent steps.")] = 5_000_000,
    envs: Annotated[int, typer.Option(help="Parallel environments.")] = 8,
    name: Annotated[Optional[str], typer.Option(help="Folder under --policies-dir (default: A, or E with --energy).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue the run in policies/NAME from its checkpoint.")] = False,
    vec_env: Annotated[str, typer.Option(help="'dummy' (one process) or 'subproc' (one process per env).")] = "dummy",
    policies_dir: Annotated[Path, typer.Option(help="Where policies are written.")] = Path("policies"),
) -> None:
    """Train a PPO policy with the paper's curriculum and settings (sec. III-C, III-D)."""
    from cranebench.training import TrainConfig, train as run_training

    config = TrainConfig(name=name or ("E" if energy else "A"), energy=energy, seed=seed, steps=steps,
                         n_envs=envs, vec_env=vec_env)
    try:
        config.validate()
        out = run_training(config, policies_dir=policies_dir, resume=resume, command=_command_line())
    except (ValueError, FileExistsError, FileNotFoundError) as exc:
        _fail(str(exc))
    except KeyboardInterrupt:
        err.print(f"interrupted: checkpoint written to {policies_dir / config.name}; continue with --resume")
        raise typer.Exit(130)
    console.print(f"policy written to {out}")


def main() -> None:
    app()


if __name__ == "__main__":
    main()

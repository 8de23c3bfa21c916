"""``snowlo train``'s progress: a bar over each epoch's steps and one line per epoch."""

from __future__ import annotations

from contextlib import contextmanager

from .common import err_console


@contextmanager
def progress_callbacks(validating: bool, shown: bool = True):
    """(on_step, on_epoch) for model.train.train, printing on stderr; ``shown`` False (not rank 0): silent."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    columns = (TextColumn("[bold]epoch {task.fields[epoch]}"), BarColumn(), MofNCompleteColumn(), TextColumn("loss {task.fields[loss]}"), TimeElapsedColumn())
    with Progress(*columns, console=err_console, disable=not shown or not err_console.is_terminal) as progress:  # a bar only on a terminal
        task = progress.add_task("train", total=None, epoch=1, loss="-")
        state = {"epoch": 1}

        def on_step(step: int, total: int, loss: float) -> None:
            progress.update(task, completed=step, total=total, loss=f"{loss:.4f}", epoch=state["epoch"])

        def on_epoch(log) -> None:
            state["epoch"] = log.epoch + 1
            validation = _validation(log) if validating else ""
            progress.console.print(f"epoch {log.epoch}: loss {log.train_loss:.4f}, lr {log.lr:.2g}, {log.seconds:.0f} s{validation}")

        yield on_step, on_epoch


def _validation(log) -> str:
    return (
        f", val t_rel {log.val_t_rel:.2f} % r_rel {log.val_r_rel:.2f} deg/100m ATE {log.val_ate:.2f} m"
        f" (ground-aligned: {log.val_aligned_t_rel:.2f} % {log.val_aligned_r_rel:.2f} deg/100m; from the prior: {log.val_prior_t_rel:.2f} %"
        f" {log.val_prior_r_rel:.2f} deg/100m), val loss {log.val_loss:.4f}, step error {log.val_step_m:.3f} m"
    )

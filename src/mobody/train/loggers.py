"""The optional external loggers of a run (`--logger tensorboard|wandb`)."""

from __future__ import annotations

from pathlib import Path

from mobody.errors import MobodyError
from mobody.train.owned import record

LOGGER_PACKAGES = {
    "tensorboard": ("tensorboardX", "TensorBoard logging needs tensorboardX: pip install 'mobody[wandb]'"),
    "wandb": ("wandb", "W&B logging needs wandb: pip install 'mobody[wandb]'"),
}
"""The package each `--logger` needs, and the error when it is missing."""


def check_logger(kind: str) -> None:
    """Refuse a `--logger` whose package is missing (before any run directory is written)."""
    import importlib.util

    if kind in LOGGER_PACKAGES and importlib.util.find_spec(LOGGER_PACKAGES[kind][0]) is None:
        raise MobodyError(LOGGER_PACKAGES[kind][1])


class _TensorBoard:
    def __init__(self, run_dir: Path):
        check_logger("tensorboard")
        from tensorboardX import SummaryWriter

        self.writer = SummaryWriter(str(run_dir / "tensorboard"))

    def log(self, step: int, values: dict) -> None:
        for k, v in values.items():
            if k != "step" and isinstance(v, float):
                self.writer.add_scalar(k, v, step)

    def close(self) -> None:
        self.writer.close()


class _WandB:
    def __init__(self, run_dir: Path, config: dict):
        check_logger("wandb")
        import wandb

        self.run_dir = run_dir
        self.run = wandb.init(project="mobody", config=config, dir=str(run_dir), name=run_dir.name)
        record(run_dir, "wandb")  # what W&B wrote is the run's: --overwrite may remove it

    def log(self, step: int, values: dict) -> None:
        self.run.log({k: v for k, v in values.items() if k != "step"}, step=step)
        record(self.run_dir, "wandb")

    def close(self) -> None:
        self.run.finish()
        record(self.run_dir, "wandb")


def external_logger(kind: str, run_dir: Path, config: dict):
    if kind == "tensorboard":
        return _TensorBoard(run_dir)
    if kind == "wandb":
        return _WandB(run_dir, config)
    return None

"""The levels behaviour policies are trained to (`mobody data make`): the target return and band
of a source robot (D4RL's medium level; ODRL's for Adroit) and of a target task (ODRL's), and
what a policy's file and data record of where its training ended."""

from __future__ import annotations

from typing import Protocol

from mobody.data.behavior import BehaviorResult, Level
from mobody.envs import get_task
from mobody.envs.scores import D4RL_MEDIUM_SCORE, D4RL_REFERENCE_RETURNS, DEFAULT_EXPERT_RETURN, RANDOM_RETURN


class Bands(Protocol):
    """The level settings of a build (`make.MakeConfig` has them)."""

    source_band: float
    target_score: float
    target_band: float


def source_reference(robot: str) -> tuple[float, float]:
    """(random, expert) returns the source level is measured in: D4RL's for the locomotion robots,
    ODRL's for Adroit (D4RL has no medium-level Adroit data to match)."""
    if robot in D4RL_REFERENCE_RETURNS:
        return D4RL_REFERENCE_RETURNS[robot]
    return RANDOM_RETURN[robot], DEFAULT_EXPERT_RETURN[robot]


def source_level(robot: str, config: Bands) -> Level:
    random, expert = source_reference(robot)
    if robot in D4RL_MEDIUM_SCORE:
        score, band = D4RL_MEDIUM_SCORE[robot], config.source_band
        definition = f"D4RL medium-v2 level of {robot}: normalized {score} +- {band} (D4RL reference returns)"
    else:  # Adroit: the paper's "about 50% of expert" on the unchanged hand, ODRL's references
        score, band = config.target_score, config.target_band
        definition = f"ODRL normalized {score} +- {band} on the unchanged {robot} hand (no D4RL medium level)"

    def to_return(s: float) -> float:
        return random + s / 100.0 * (expert - random)

    return Level(
        target_return=to_return(score),
        low=to_return(score - band),
        high=to_return(score + band),
        definition=definition,
    )


def target_level(task: str, config: Bands) -> Level:
    spec = get_task(task)

    def to_return(s: float) -> float:
        return spec.ref_random + s / 100.0 * (spec.ref_expert - spec.ref_random)

    return Level(
        target_return=to_return(config.target_score),
        low=to_return(config.target_score - config.target_band),
        high=to_return(config.target_score + config.target_band),
        definition=f"ODRL normalized {config.target_score} +- {config.target_band} on {task}",
    )


def behavior_metadata(result: BehaviorResult, level: Level, task: str, domain: str, warm: bool) -> dict:
    """What a behaviour policy's file and data record of its training: its level, band and
    evaluations (returns normalized with `source_reference` or the task's ODRL references)."""
    spec = get_task(task)
    if domain == "source":
        random, expert = source_reference(spec.robot)
    else:
        random, expert = spec.ref_random, spec.ref_expert
    return {
        "algorithm": "sac",
        "level_definition": level.definition,
        "target_return": level.target_return,
        "accepted_returns": [level.low, level.high],
        "return": result.chosen.mean_return,
        "normalized_score": 100.0 * (result.chosen.mean_return - random) / (expert - random),
        "reference_returns": [random, expert],
        "in_band": result.in_band,
        "checkpoint_env_steps": result.chosen.env_steps,
        "trained_env_steps": result.env_steps,
        "training_seconds": result.seconds,
        "evaluations": [[e.env_steps, e.mean_return] for e in result.evaluations],
        "confirmations": confirmations(result.evaluations),
        "warm_started_from_source": warm,
    }


def confirmations(evaluations, offset: int = 0) -> list[list]:
    """[env step, the screening's mean, the confirmed mean, episodes] of each evaluation that
    reached the band and was confirmed (`BehaviorConfig.confirm_episodes`)."""
    return [[offset + e.env_steps, e.screened, e.mean_return, len(e.returns)] for e in evaluations
            if e.screened is not None]  # fmt: skip

"""Silences the ManiSkill log lines that are known to be harmless in this project, and only those:
every env worker would otherwise print them before a run's first status line."""

import logging

HARMLESS = (
    # RecordEpisode records ManiSkill's git commit; a pip install has none.
    "mani_skill is not installed with git",
    # The default render device is CUDA's; state-only simulation and CPU video rendering need none.
    'but CUDA device was not found. Falling back to "cpu" device',
)


class DropHarmless(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        return not any(text in message for text in HARMLESS)


def quiet_maniskill() -> None:
    logger = logging.getLogger("mani_skill ")  # ManiSkill's logger name has a trailing space
    if not any(isinstance(f, DropHarmless) for f in logger.filters):
        logger.addFilter(DropHarmless())

"""The exception types a run ends with on purpose: bad input, a signal, a lost worker, a full disk."""

import signal


class InputError(ValueError):
    """Input that stops a run before it writes anything: the message is one
    line naming the problem (file, line, field, allowed values), and the
    command-line tools print it and exit with code 2."""


class Interrupted(KeyboardInterrupt):
    """A run stopped by SIGINT or SIGTERM. Raised by the driver once the
    round in flight is done and its checkpoint written (``saved``), so
    ``--resume`` continues from there; or by the command-line tools' handler
    outside training. The tools print one line and exit with ``128 + signum``
    (130 for SIGINT, 143 for SIGTERM).

    Attributes:
        signum: The signal.
        agent_steps: Agent-steps trained when it stopped (None: outside training).
        episodes, total_episodes: Episodes done and the run's budget (None: outside training).
    """

    def __init__(self, signum: int, agent_steps: int | None = None, episodes=None, total_episodes=None):
        super().__init__(signal.Signals(signum).name)
        self.signum, self.agent_steps = signum, agent_steps
        self.episodes, self.total_episodes = episodes, total_episodes
        self.hint = ""  # how to continue, set by the tool that knows the folder

    @property
    def exit_code(self) -> int:
        return 128 + self.signum

    def line(self) -> str:
        """The one line the tools print."""
        where = ""
        if self.agent_steps is not None:
            where = f" at {self.agent_steps:,} agent-steps ({self.episodes:,} of {self.total_episodes:,} episodes)"
        return f"interrupted by {signal.Signals(self.signum).name}{where}" + (f"; {self.hint}" if self.hint else "")


class RunFailed(RuntimeError):
    """A run that cannot go on for a reason outside it (a lost worker, a full
    disk): the message is one line, the last checkpoint is kept, and the
    command-line tools print it and exit with code 1."""


class WorkerLost(RunFailed):
    """A training worker process died (killed by a signal, or the OOM killer):
    the driver stopped the others; the last checkpoint is kept."""


class DiskFull(RunFailed):
    """A write failed for lack of space (or quota); the file it was to
    replace, and the last checkpoint, are left as they were."""

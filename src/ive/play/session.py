"""A person's run in a thread of its own: `PlaySession` starts (or resumes) a human method's run beside a server.

The run itself is `ive.methods.explore` / `resume` of a ``human-*`` method, exactly as any method runs;
this module gives it a `HumanChannel` (the session finds it by run directory), runs it in a thread
so a web server can feed the channel, and tells the server when it is over. It knows nothing of HTTP.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path

from ive.methods import ExploreResult, explore, resume
from ive.methods.human import HumanChannel, Paused, attach_channel, detach_channel
from ive.runs.config import ConfigError, ExploreConfig
from ive.runs.recorder import CONFIG_FILE, STORE_FILE


class PlaySession:
    """A human method's run going on in a background thread, fed through `channel`.

    `PlaySession.start(config, out)` begins a new run, `PlaySession.resume(out)` continues one;
    `ready` is set once the session takes commands (or has failed), `done` once it is over; then
    `result` holds the run's `ExploreResult` (None when it was paused before its first interaction)
    and `error` what stopped it, if anything did. `close()` pauses the session and waits for it.
    """

    def __init__(self, out: Path, run: Callable[[], ExploreResult], on_done: Callable[[], None] | None = None) -> None:
        self.out = Path(out)
        self.channel: HumanChannel = attach_channel(self.out)
        self.result: ExploreResult | None = None
        self.error: BaseException | None = None
        self.done = threading.Event()
        self.on_done = on_done
        self._run = run
        self._thread = threading.Thread(target=self._main, name=f"ive-play {self.out.name}", daemon=True)

    @classmethod
    def start(cls, config: ExploreConfig, out: Path, on_done: Callable[[], None] | None = None) -> PlaySession:
        """Begin the run `config` (a human method's) in the new run directory `out`."""
        out = Path(out)
        if (out / STORE_FILE).exists():
            raise ConfigError(f"{out} already holds a run: continue it with `ive play --resume {out}`")
        session = cls(out, lambda: explore(config, out), on_done)
        session._thread.start()
        return session

    @classmethod
    def resume(cls, out: Path, on_done: Callable[[], None] | None = None) -> PlaySession:
        """Continue the person's run in `out` where it was left (paused, killed, or finished and reopened)."""
        out = Path(out)
        config = ExploreConfig.load(out / CONFIG_FILE)
        if config.agent.kind != "human":
            raise ConfigError(f"{out} is a run of an agent, not of a person: continue it with `ive explore --resume`")
        session = cls(out, lambda: resume(out), on_done)
        session._thread.start()
        return session

    def wait_ready(self, timeout: float = 30.0) -> None:
        """Block until the session takes commands; raises what stopped it if it failed before that."""
        deadline = time.monotonic() + timeout
        while not self.done.is_set() and time.monotonic() < deadline:
            state = self.channel.state()
            if state is not None and state.status in ("waiting", "executing"):
                return
            time.sleep(0.02)
        self.done.wait(max(0.0, deadline - time.monotonic()))
        if self.error is not None:
            raise self.error
        if not self.done.is_set():
            raise TimeoutError(f"the session in {self.out} did not start within {timeout:g} s")

    def close(self, timeout: float = 30.0) -> None:
        """Pause the session (nothing recorded is lost) and wait for its thread to end."""
        if not self.done.is_set():
            self.channel.pause()
        self._thread.join(timeout)

    def __enter__(self) -> PlaySession:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _main(self) -> None:
        try:
            self.result = self._run()
        except Paused:
            pass
        except BaseException as error:  # reported to whoever waits; the thread must not die silently
            self.error = error
            self.channel.close("failed", f"{type(error).__name__}: {error}")
        finally:
            self.channel.close("paused")  # only if the session had not closed it itself
            detach_channel(self.out)
            self.done.set()
            if self.on_done is not None:
                self.on_done()

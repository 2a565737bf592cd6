"""`ive play` and `ive view`: a browser page where a person explores (the paper's human baselines) and where
any run, finished or still being written, can be watched step by step.

- `PlaySession`: a human method's run (`ive.methods.human`) in a thread, fed by the page's commands.
- `create_app(run_dir, session=None)`: the web app (Starlette) serving the page, its JSON endpoints and
  the run's frames; read-only without a session (`ive view`).
- `PlayServer`: the app bound to 127.0.0.1, in this thread or a background one.
- `RunReader`: a run store read as the page's timeline, following new interactions as they are stored.

The page is plain HTML, CSS and JavaScript served from the package (`static/`): no build step, nothing
loaded from the network. This package sits above the composition root (`ive.methods`).
"""

from .reader import Position, RunReader
from .server import PlayServer, create_app
from .session import PlaySession

__all__ = ["PlayServer", "PlaySession", "Position", "RunReader", "create_app"]

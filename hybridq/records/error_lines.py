"""How an error reaches the terminal: one line (`error: ...` on stderr, in the run's log).

Shared by the commands that compose a Hydra config and run training (`hybridq.train`,
`hybridq.soak`), and by the checkpoint checks, whose messages quote an inner error.
"""

from __future__ import annotations

from dataclasses import fields, is_dataclass

from hydra.errors import MissingConfigException, OverrideParseException
from omegaconf.errors import ConfigAttributeError, ConfigKeyError, OmegaConfBaseException


def one_line(text: object) -> str:
    """`text` with its lines joined by "; " (messages end up on one terminal line)."""
    return "; ".join(line.strip() for line in str(text).splitlines() if line.strip())


def hydra_error_line(exc: BaseException) -> str:
    """One line for an error Hydra raised while composing the config."""
    if isinstance(exc, MissingConfigException) and exc.options is not None:
        head = str(exc).splitlines()[0].removeprefix("In 'config': ")
        group = (exc.missing_cfg_file or "").rsplit("/", 1)[0]
        options = [o for o in exc.options if not o.endswith("_schema")]
        return f"{head} (available {group} options: {', '.join(options)})"
    if isinstance(exc, OverrideParseException):
        return f"cannot parse override {exc.override!r}: {one_line(exc.message)}"
    if isinstance(exc, MissingConfigException):
        return one_line(exc)
    head = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    cause = exc.__cause__ if isinstance(exc.__cause__, OmegaConfBaseException) else None
    if cause is None and isinstance(exc, OmegaConfBaseException):
        cause, head = exc, ""
    if cause is None:
        return one_line(exc)
    msg = (getattr(cause, "msg", None) or str(cause)).splitlines()[0]
    line = f"{head.rstrip('.')}: {msg}" if head else msg
    schema = getattr(cause, "object_type", None)
    if isinstance(cause, ConfigKeyError | ConfigAttributeError) and is_dataclass(schema):
        line += f" (keys of {schema.__name__}: {', '.join(f.name for f in fields(schema))})"
    return line

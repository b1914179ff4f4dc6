"""Commands of this module are registered on `cli.app.app` at import."""

from .app import app, bench_app  # noqa: F401

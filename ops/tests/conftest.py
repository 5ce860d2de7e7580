"""The operations tools' tests share the product suite's setup: importing tests/conftest.py sets
its fast-compile XLA flag before JAX starts, and brings its ``trained_run`` fixture (a 2-seed
toy/reach run trained by the real CLI) that the campaign's analyse / ship steps act on."""

from tests.conftest import trained_run  # noqa: F401 (a fixture: pytest finds it by name here)

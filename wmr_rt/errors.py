"""The one root of the package's exceptions, as python-can has one ``CanError``.

Every exception class defined in :mod:`wmr_rt` (and in the harness's ``hil``) derives from :class:`WmrRtError`,
and also from the builtin it meant before (``ValueError`` for bad input such as ``ConfigError``, ``RuntimeError``
for a refused start such as ``SessionError``), so that ``except WmrRtError`` catches anything the package raises
on purpose and an existing ``except ValueError`` still catches what it caught.

Left out on purpose: the session's ``BaseException`` control-flow signals (a stop signal or a lost output during
bring-up), which must unwind past ``except Exception`` as ``KeyboardInterrupt`` does.
"""

from __future__ import annotations


class WmrRtError(Exception):
    """The root of every exception the package raises on purpose; the message names the problem."""

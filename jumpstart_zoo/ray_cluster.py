"""Connecting to Ray for the ``ray`` executors (batch re-evaluation and sweeps).

Both executors refuse bad input before anything runs: an executor other than ``local`` or
``ray``, and a Ray address that is not ``auto``, ``<host>:<port>`` (a cluster's GCS address,
what ``ray start --head`` prints) or ``ray://<host>:<port>`` (Ray Client), or one where nothing
answers, raise :class:`~jumpstart_zoo.errors.InvalidOption` naming the value and the valid
forms (the CLIs print it as one line, exit code 2). Ray itself would wait about a minute on an
address where nothing listens (and may never return); a TCP connect with a 5 s timeout to
the address Ray will really use answers first (Ray replaces a loopback host by this machine's
address, so a cluster bound to 127.0.0.1 only cannot take a driver).

The environment variables in :data:`FORWARDED_ENV` that are set on the driver are forwarded to
every Ray worker (the job's ``runtime_env``), so workers find the same datasets
(``MINARI_DATASETS_PATH``) and caches. Nothing else about the driver's machine is assumed.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
from collections.abc import Iterator
from typing import Any

from .errors import InvalidOption

__all__ = ["EXECUTORS", "ADDRESS_FORMS", "FORWARDED_ENV", "check_executor", "check_address",
           "connected"]

EXECUTORS = ("local", "ray")
#: What ``--ray-address`` accepts (for error messages).
ADDRESS_FORMS = ("auto", "<host>:<port>", "ray://<host>:<port>")
#: Environment variables forwarded to Ray workers (where datasets and caches live).
FORWARDED_ENV = ("JUMPSTART_ZOO_HOME", "MINARI_DATASETS_PATH", "HF_HOME", "HF_HUB_CACHE",
                 "HF_HUB_OFFLINE", "JUMPSTART_ZOO_DEFAULT")
_HOST = re.compile(r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9](?:[A-Za-z0-9.-]{0,252}[A-Za-z0-9])?)$")
CONNECT_TIMEOUT_S = 5.0


def check_executor(executor: Any) -> str:
    """The executor, if it is ``local`` or ``ray``.

    Raises:
        InvalidOption: anything else (names the value and both choices).
    """
    if not isinstance(executor, str) or executor not in EXECUTORS:
        raise InvalidOption("executor", executor, EXECUTORS)
    return executor


def check_address(address: Any, *, reachable: bool = True) -> str:
    """A well-formed Ray address, checked to answer (unless ``auto`` or ``reachable=False``).

    Args:
        address: ``auto``, ``<host>:<port>`` or ``ray://<host>:<port>`` (port 1..65535).
        reachable: also open a TCP connection to ``host:port`` (timeout 5 s).

    Returns:
        The address, stripped of surrounding whitespace.

    Raises:
        InvalidOption: malformed, or nothing answers at ``host:port``.
    """
    if not isinstance(address, str) or not address.strip() or len(address) > 300:
        raise InvalidOption("ray-address", address, ADDRESS_FORMS)
    value = address.strip()
    if value == "auto":
        return value
    rest = value[len("ray://"):] if value.startswith("ray://") else value
    host, sep, port = rest.rpartition(":")
    if not sep or not _HOST.match(host) or not port.isdigit() or not 0 < int(port) < 65536:
        raise InvalidOption("ray-address", address, ADDRESS_FORMS,
                            reason="expected a host and a port from 1 to 65535")
    if reachable:
        for target in dict.fromkeys((host.strip("[]"), _as_ray_connects(host.strip("[]")))):
            try:
                with socket.create_connection((target, int(port)), timeout=CONNECT_TIMEOUT_S):
                    pass
            except OSError as exc:
                via = "" if target == host.strip("[]") else (
                    f" (Ray connects to a loopback address through this machine's address "
                    f"{target}: start the cluster on that address, not on loopback)")
                raise InvalidOption("ray-address", address, ADDRESS_FORMS,
                                    reason=f"nothing answers at {target}:{port}: "
                                           f"{exc.strerror or type(exc).__name__}{via}") from None
    return value


def _as_ray_connects(host: str) -> str:
    """The host Ray's driver will really connect to.

    Ray replaces a loopback host (``localhost``, ``127.0.0.1``, ``::1``) by this machine's address.
    """
    try:
        from ray._private.services import resolve_ip_for_localhost

        return str(resolve_ip_for_localhost(host))
    except Exception:  # another Ray version: check the host as given
        return host


@contextlib.contextmanager
def connected(address: str | None, *, num_cpus: int | None = None) -> Iterator[bool]:
    """Ray, initialized for the duration of the block (if it was not already).

    Args:
        address: a cluster (see :func:`check_address`); None starts a local Ray with
            ``num_cpus`` CPUs (default: all of this machine's).
        num_cpus: CPUs of that local Ray (ignored with an address).

    Yields:
        True when this call initialized Ray (and shuts it down at the end).

    Raises:
        InvalidOption: a bad or unreachable address, or ``auto`` with no running cluster.
    """
    import ray

    if ray.is_initialized():
        yield False
        return
    env = {k: os.environ[k] for k in FORWARDED_ENV if k in os.environ}
    env["OMP_NUM_THREADS"] = "1"
    kwargs: dict[str, Any] = {"runtime_env": {"env_vars": env}, "include_dashboard": False,
                              "log_to_driver": False, "logging_level": "ERROR"}
    if address is None:
        kwargs["num_cpus"] = num_cpus or os.cpu_count() or 1
    else:
        kwargs["address"] = check_address(address)
    try:
        ray.init(**kwargs)
    except ConnectionError as exc:
        raise InvalidOption("ray-address", address, ADDRESS_FORMS,
                            reason=f"no Ray cluster there: {str(exc).splitlines()[0][:200]}") from None
    try:
        yield True
    finally:
        ray.shutdown()

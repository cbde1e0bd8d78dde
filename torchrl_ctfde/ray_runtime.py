"""Ray for torchrl_ctfde: a loopback-only local Ray, or a bounded connection to an existing cluster.

Ray is the optional extra ``distributed`` (``pip install -e ".[distributed]"``); this module
imports it only when a function needs it, so the package works without it.

A local Ray started here (:func:`init_local_ray`) keeps every socket on the loopback address:
the GCS, the raylet, the object manager, the workers' gRPC servers, the dashboard agent and the
runtime-env agent listen on ``127.0.0.1`` only, and the dashboard is off. ``ray.init(
_node_ip_address="127.0.0.1")`` alone does not do that: Ray replaces a loopback node address by
the machine's routable one (``ray._private.services.resolve_ip_for_localhost``) and its gRPC
servers then listen on every interface. Ray keeps the loopback address only when it runs as a
single-machine Ray (``ray_constants.ENABLE_RAY_CLUSTER`` false, the environment variable
``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, Ray's own local-only mode on Windows and macOS), so
:func:`init_local_ray` sets that while Ray starts (the processes it starts inherit it) and
restores it afterwards. :func:`ray_listeners` lists what the local Ray's processes listen on.

:func:`connect_ray` joins a running cluster (``ray start --head`` on the head node) and fails
within ``timeout`` seconds, with a message naming the config key, where ``ray.init`` itself
would wait for minutes for an address that does not answer.

``ray.init`` in the main thread replaces the SIGTERM handler by one that exits the process; both
functions put back the handlers that were there (the clean stops of :mod:`torchrl_ctfde.stopping`).
"""
from __future__ import annotations

import contextlib
import ipaddress
import logging
import os
import shutil
import signal
import socket
import subprocess
import threading
from pathlib import Path
from typing import Dict, List, Optional, Tuple

__all__ = [
    "DISTRIBUTED_EXTRA",
    "connect_ray",
    "ensure_ray",
    "init_local_ray",
    "parse_ray_address",
    "ray_listeners",
    "require_ray",
]

#: How to install Ray for this package (the optional extra ``distributed``).
DISTRIBUTED_EXTRA = 'pip install -e ".[distributed]"'

_CLUSTER_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"
_LOCAL_DEFAULTS = dict(
    address="local",  # always a new local Ray: never join a cluster someone else started on this machine
    _node_ip_address="127.0.0.1",
    include_dashboard=False,
    dashboard_host="127.0.0.1",
    logging_level="warning",
)


def require_ray(feature: str = "this feature"):
    """Imports and returns :mod:`ray`, or raises an ``ImportError`` that names the extra to install.

    Examples:
        >>> import importlib.util
        >>> from torchrl_ctfde.ray_runtime import require_ray
        >>> importlib.util.find_spec("ray") is None or require_ray().__name__ == "ray"
        True
    """
    try:
        import ray
    except ImportError as err:
        raise ImportError(
            f"{feature} needs Ray, the optional extra 'distributed' of torchrl_ctfde: {DISTRIBUTED_EXTRA} "
            "(in the project checkout; or pip install 'ray>=2.61,<3')."
        ) from err
    return ray


def parse_ray_address(address: str, key: str = "ray_address") -> Optional[Tuple[str, int]]:
    """``(host, port)`` of a cluster address ``host:port`` or ``ray://host:port``; ``None`` for ``"auto"``.

    Raises:
        ValueError: naming ``key``, for anything else (an empty string, no port, a port outside 1..65535).

    Examples:
        >>> from torchrl_ctfde.ray_runtime import parse_ray_address
        >>> parse_ray_address("10.0.0.5:6379"), parse_ray_address("ray://head:10001"), parse_ray_address("auto")
        (('10.0.0.5', 6379), ('head', 10001), None)
        >>> parse_ray_address("10.0.0.5", key="collector.ray_address")
        Traceback (most recent call last):
        ...
        ValueError: collector.ray_address must be 'host:port', 'ray://host:port' or 'auto' (a running Ray cluster's head), got '10.0.0.5'.
    """
    allowed = "'host:port', 'ray://host:port' or 'auto' (a running Ray cluster's head)"
    if not isinstance(address, str) or not address.strip():
        raise ValueError(f"{key} must be {allowed}, got {address!r}.")
    if address == "auto":
        return None
    rest = address[len("ray://"):] if address.startswith("ray://") else address
    host, sep, port = rest.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"{key} must be {allowed}, got {address!r}.")
    return host, int(port)


def _is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@contextlib.contextmanager
def _single_machine_ray():
    """Ray's single-machine mode (loopback node address) for the processes started in the block."""
    from ray._private import ray_constants

    before_env, before_flag = os.environ.get(_CLUSTER_ENV), ray_constants.ENABLE_RAY_CLUSTER
    os.environ[_CLUSTER_ENV] = "0"
    ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        ray_constants.ENABLE_RAY_CLUSTER = before_flag
        if before_env is None:
            os.environ.pop(_CLUSTER_ENV, None)
        else:
            os.environ[_CLUSTER_ENV] = before_env


@contextlib.contextmanager
def _kept_signal_handlers():
    """Puts back the SIGTERM / SIGINT handlers that ``ray.init`` replaces (main thread only)."""
    main = threading.current_thread() is threading.main_thread()
    saved = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)} if main else {}
    try:
        yield
    finally:
        for s, handler in saved.items():
            if signal.getsignal(s) is not handler and handler is not None:
                signal.signal(s, handler)


class _DropThreadSigtermWarning(logging.Filter):
    # ray.init off the main thread says it could not install its SIGTERM handler: that is intended here
    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith("SIGTERM handler is not set")


def init_local_ray(num_cpus: Optional[int] = None, **init_kwargs) -> bool:
    """Starts a local, loopback-only Ray unless Ray is already initialised in this process.

    Every server of the new Ray listens on ``127.0.0.1`` (see the module docstring), the dashboard
    is off, and ``address="local"`` makes it a new Ray even where another one runs on the machine.

    Args:
        num_cpus: the CPUs the local Ray schedules (default: all of the machine's).
        **init_kwargs: further ``ray.init`` arguments (they override the loopback defaults).

    Returns:
        ``True`` if this call started Ray (the caller then owns it and calls ``ray.shutdown()``),
        ``False`` if Ray was already initialised (it is left as it is).

    Raises:
        ValueError: ``num_cpus`` not ``None`` or an integer >= 1. ImportError: Ray is not installed
        (the message names the extra).

    Examples:
        Starting Ray takes seconds, so this is not run as a doctest::

            import ray
            from torchrl_ctfde.ray_runtime import init_local_ray, ray_listeners

            started = init_local_ray(num_cpus=2)
            print({addr for addr, *_ in ray_listeners()})   # {'127.0.0.1'}
            if started:
                ray.shutdown()
    """
    if num_cpus is not None and (isinstance(num_cpus, bool) or not isinstance(num_cpus, int) or num_cpus < 1):
        raise ValueError(f"num_cpus must be None or an integer >= 1, got {num_cpus!r}.")
    ray = require_ray("a local Ray")
    if ray.is_initialized():
        return False
    kwargs = {**_LOCAL_DEFAULTS, "num_cpus": num_cpus, **init_kwargs}
    with _single_machine_ray(), _kept_signal_handlers():
        ray.init(**kwargs)
    return True


def connect_ray(address: str, timeout: float = 15.0, key: str = "ray_address", **init_kwargs) -> bool:
    """Connects this process to a running Ray cluster, or fails within about ``timeout`` seconds.

    A ``host:port`` address is first checked with a plain TCP connection (an address where nothing
    listens fails at once); ``ray.init`` then runs in a helper thread that is given ``timeout``
    seconds. A loopback address (``127.0.0.1:port``, a cluster started with
    ``ray start --head --node-ip-address=127.0.0.1`` and ``RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0``, or
    by :func:`init_local_ray` in another process) is joined in Ray's single-machine mode, which
    keeps Ray from replacing it by the machine's routable address.

    Args:
        address: ``host:port`` of the head's GCS (``ray start --head`` prints it; port 6379 by
            default), ``ray://host:port`` (Ray Client) or ``"auto"`` (the cluster this machine runs).
        timeout: seconds for ``ray.init`` to connect.
        key: the config key named in error messages (``collector.ray_address``, ``--ray-address``).
        **init_kwargs: further ``ray.init`` arguments.

    Returns:
        ``True`` if this call connected (the caller owns the connection and calls ``ray.shutdown()``),
        ``False`` if Ray was already initialised in this process (left as it is).

    Raises:
        ValueError: a malformed address. ConnectionError: nothing answered at the address, or no Ray
        cluster within ``timeout`` seconds; the message names ``key`` and the address.
        ImportError: Ray is not installed.

    Examples:
        >>> import importlib.util, socket
        >>> from torchrl_ctfde.ray_runtime import connect_ray
        >>> with socket.socket() as s:
        ...     s.bind(("127.0.0.1", 0))
        ...     port = s.getsockname()[1]  # free: nothing listens there once the socket is closed
        >>> try:
        ...     _ = connect_ray(f"127.0.0.1:{port}", key="collector.ray_address")
        ... except (ConnectionError, ImportError) as err:
        ...     print("collector.ray_address" in str(err) or importlib.util.find_spec("ray") is None)
        True
    """
    if not isinstance(timeout, (int, float)) or isinstance(timeout, bool) or not timeout > 0:
        raise ValueError(f"timeout must be a number > 0, got {timeout!r}.")
    host_port = parse_ray_address(address, key)
    ray = require_ray(f"{key}={address!r}")
    if host_port is not None:
        try:
            socket.create_connection(host_port, timeout=min(5.0, float(timeout))).close()
        except OSError as err:
            raise ConnectionError(
                f"{key}={address!r}: nothing accepts connections at {host_port[0]}:{host_port[1]} ({err}). "
                f"Give the address a running Ray head prints (ray start --head), or leave {key} unset "
                "to start a local Ray."
            ) from err
    if ray.is_initialized():
        return False
    outcome: Dict[str, BaseException] = {}
    single_machine = host_port is not None and _is_loopback(host_port[0])

    def _connect():
        try:
            with _single_machine_ray() if single_machine else contextlib.nullcontext():
                ray.init(address=address, **{"logging_level": "warning", **init_kwargs})
        except BaseException as err:  # handed to the caller's thread
            outcome["error"] = err

    quiet = _DropThreadSigtermWarning()
    ray_logger = logging.getLogger("ray")
    for lg in (ray_logger, logging.getLogger("ray._private.worker")):
        lg.addFilter(quiet)
    try:
        thread = threading.Thread(target=_connect, name="torchrl_ctfde-ray-connect", daemon=True)
        thread.start()
        thread.join(timeout)
    finally:
        for lg in (ray_logger, logging.getLogger("ray._private.worker")):
            lg.removeFilter(quiet)
    if thread.is_alive():
        raise ConnectionError(
            f"{key}={address!r}: no Ray cluster answered within {timeout:g} s. Give the GCS address of a "
            f"running Ray head (ray start --head prints it, port 6379 by default), or leave {key} unset "
            "to start a local Ray."
        )
    if "error" in outcome:
        err = outcome["error"]
        raise ConnectionError(f"{key}={address!r}: could not join the Ray cluster: {type(err).__name__}: {err}") from err
    return True


def ensure_ray(address: Optional[str] = None, num_cpus: Optional[int] = None, address_key: str = "ray_address",
               cpus_key: str = "ray_num_cpus", timeout: float = 15.0) -> bool:
    """Ray for a run: joins ``address`` (:func:`connect_ray`), or starts a local one (:func:`init_local_ray`).

    Args:
        address: a running cluster's address, or ``None`` for a local loopback-only Ray.
        num_cpus: CPUs of a local Ray (``None``: all); refused together with ``address``.
        address_key, cpus_key: the names of the two settings in error messages
            (``collector.ray_address``, ``--ray-address``...).
        timeout: seconds to connect to ``address``.

    Returns:
        whether this call initialised Ray (then the caller shuts it down when done).

    Examples:
        >>> from torchrl_ctfde.ray_runtime import ensure_ray
        >>> ensure_ray("10.0.0.5:6379", num_cpus=2, address_key="collector.ray_address", cpus_key="collector.ray_num_cpus")
        Traceback (most recent call last):
        ...
        ValueError: collector.ray_num_cpus must be null with collector.ray_address (it bounds a local Ray only; the cluster's nodes say how many CPUs they give), got 2.
    """
    if address is not None:
        if num_cpus is not None:
            raise ValueError(
                f"{cpus_key} must be null with {address_key} (it bounds a local Ray only; the cluster's nodes "
                f"say how many CPUs they give), got {num_cpus!r}."
            )
        return connect_ray(address, timeout=timeout, key=address_key)
    if num_cpus is not None and (isinstance(num_cpus, bool) or not isinstance(num_cpus, int) or num_cpus < 1):
        raise ValueError(f"{cpus_key} must be null (all CPUs) or an integer >= 1, got {num_cpus!r}.")
    return init_local_ray(num_cpus=num_cpus)


def _ray_pids() -> set:
    """This process, its descendants and the processes of the current Ray session."""
    parents: Dict[int, int] = {}
    cmdlines: Dict[int, str] = {}
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
            parents[int(entry.name)] = int(stat[stat.rindex(")") + 2:].split()[1])
            cmdlines[int(entry.name)] = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except (OSError, ValueError):
            continue
    session = ""
    try:
        import ray

        if ray.is_initialized():
            session = Path(ray._private.worker._global_node.get_session_dir_path()).name
    except Exception:
        session = ""
    mine = {os.getpid()}
    grew = True
    while grew:
        new = {pid for pid, ppid in parents.items() if ppid in mine and pid not in mine}
        mine |= new
        grew = bool(new)
    if session:
        mine |= {pid for pid, cmd in cmdlines.items() if session in cmd}
    return mine


def ray_listeners() -> List[Tuple[str, int, int, str]]:
    """TCP listening sockets of the local Ray's processes: ``(address, port, pid, process name)``.

    The processes are this one, its descendants (a Ray started here: GCS, raylet, workers,
    agents) and those whose command line names the current Ray session. Read from ``ss -ltnpH``
    (iproute2), which shows the owner of sockets of this user's processes. An IPv4-mapped IPv6
    address (``[::ffff:127.0.0.1]``) is given as its IPv4 form.

    Raises:
        RuntimeError: ``ss`` is not available.

    Examples:
        >>> import shutil
        >>> from torchrl_ctfde.ray_runtime import ray_listeners
        >>> shutil.which("ss") is None or isinstance(ray_listeners(), list)
        True
    """
    if shutil.which("ss") is None:
        raise RuntimeError("ray_listeners needs `ss` (iproute2) to list listening sockets.")
    out = subprocess.run(["ss", "-ltnpH"], capture_output=True, text=True, check=True).stdout
    pids = _ray_pids()
    found = []
    for line in out.splitlines():
        parts = line.split()
        if len(parts) < 6 or "pid=" not in line:
            continue
        local = parts[3]
        addr, _, port = local.rpartition(":")
        addr = addr.strip("[]")
        if addr.startswith("::ffff:"):
            addr = addr[len("::ffff:"):]
        users = line[line.index("users:"):]
        for chunk in users.split("),(")[0:]:
            if "pid=" not in chunk:
                continue
            pid = int(chunk.split("pid=")[1].split(",")[0])
            name = chunk.split('"')[1] if '"' in chunk else ""
            if pid in pids:
                found.append((addr, int(port), pid, name))
    return found

"""Scale-out on a Ray cluster (the optional extra ``activepose[cluster]``): one generic ordered map over tasks.

:func:`connect` joins a Ray cluster (``"auto"``: the one running here, else a local one started in this process;
``"HOST:PORT"``: that cluster's head, refused within :data:`CONNECT_TIMEOUT_S` where nothing answers).
:func:`ray_imap` runs ``fn(item, *args)`` as one Ray task per item and yields ``(index, result)`` as tasks finish;
:func:`ray_map` returns the results in item order. ``fn`` must be a module-level function (the workers import it
by name: of activepose, or of a package every node has): ``synth`` maps its per-scene function, ``evaluate`` its
per-bin one, and a training fan-out (e.g. a sweep) would request a GPU per task with :func:`task_gpus`.

The workers must run the same activepose as this process: a local cluster does (its workers start from this
interpreter); on a real cluster install the same version on every node, or ship it with a runtime environment
(``connect(address, runtime_env={"py_modules": ["src/activepose"]})``, or the environment variable
``ACTIVEPOSE_RAY_RUNTIME_ENV`` holding that JSON). Each task reports a fingerprint of the activepose sources it
ran; a worker with other sources stops the map with an :class:`~activepose.errors.InputError`. See
``docs/cluster.md``.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
import os
import socket
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import Any

from activepose.errors import InputError

__all__ = ["CONNECT_TIMEOUT_S", "INSTALL_HINT", "cluster_cpus", "connect", "ray_imap", "ray_map", "task_gpus"]

log = logging.getLogger(__name__)

CONNECT_TIMEOUT_S = 30.0
"""The longest :func:`connect` takes to refuse an address where no Ray cluster answers."""
INSTALL_HINT = "pip install 'activepose[cluster]'"
RUNTIME_ENV_VAR = "ACTIVEPOSE_RAY_RUNTIME_ENV"
"""Environment variable: a JSON runtime environment for the Ray workers (e.g. ``{"py_modules": [...]}``)."""

_PROBE_S = 5.0  # an answering GCS replies to the HTTP/2 preface in milliseconds
# HTTP/2 client preface + an empty SETTINGS frame: a gRPC server (Ray's GCS, a Ray Client server) answers with
# its own SETTINGS frame; a port that takes the connection and says nothing (or something else) is no cluster.
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])
# Ray retries a silent GCS for minutes; while connecting to a given address these bound it to one try of
# ~8 s (measured: ~19 s in all against a port that accepts and never answers). A value already set stays.
_CONNECT_ENV = {"RAY_gcs_server_port_wait_time_s": "1", "RAY_py_gcs_connect_timeout_s": "8"}


def _ray():
    try:
        import ray
    except ImportError:
        raise InputError(f"running on a Ray cluster needs Ray: {INSTALL_HINT}") from None
    return ray


def _parse(address: str, name: str) -> tuple[str, int]:
    """``(host, port)`` of ``HOST:PORT`` or ``ray://HOST:PORT``."""
    rest = address[len("ray://"):] if address.startswith("ray://") else address
    host, sep, port = rest.rpartition(":")
    host = host.strip("[]")  # [::1]:6379
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise InputError(f"{name} {address}: expected auto or HOST:PORT (the Ray head, e.g. 10.0.0.5:6379)")
    return host, int(port)


def _probe(host: str, port: int, timeout_s: float) -> str | None:
    """Why no gRPC server answers at ``host:port`` within ``timeout_s``; ``None`` when one does."""
    deadline = time.monotonic() + timeout_s
    try:
        with socket.create_connection((host, port), timeout=timeout_s) as s:
            s.sendall(_H2_PREFACE)
            got = b""
            while len(got) < 9:
                s.settimeout(max(deadline - time.monotonic(), 0.01))
                chunk = s.recv(9 - len(got))
                if not chunk:
                    return "it closed the connection without answering"
                got += chunk
    except socket.gaierror as e:
        return f"unknown host ({e.strerror or e})"
    except TimeoutError:
        return f"no answer within {timeout_s:g} s"
    except ConnectionRefusedError:
        return "connection refused"
    except OSError as e:
        return e.strerror or str(e)
    return None if got[3] == 4 else "it does not speak Ray's protocol (gRPC)"


def _local_ips() -> set[str]:
    ips = {"127.0.0.1", "::1"}
    try:
        ips.update(a[4][0] for a in socket.getaddrinfo(socket.gethostname(), None))
    except OSError:
        pass
    try:
        import ray.util

        ips.add(ray.util.get_node_ip_address())
    except Exception:  # noqa: BLE001 - only a hint for comparing addresses
        pass
    return ips


def _same_cluster(address: str, gcs_address: str) -> bool:
    def ip(host):
        try:
            return socket.getaddrinfo(host, None)[0][4][0]
        except OSError:
            return host

    (h1, p1), (h2, p2) = _parse(address, "address"), _parse(gcs_address, "address")
    if p1 != p2:
        return False
    a, b = ip(h1), ip(h2)
    local = _local_ips()
    return a == b or (a in local and b in local)


def _runtime_env(runtime_env: dict | None) -> dict | None:
    if runtime_env is not None:
        return runtime_env
    text = os.environ.get(RUNTIME_ENV_VAR)
    if not text:
        return None
    try:
        env = json.loads(text)
    except ValueError as e:
        raise InputError(f"{RUNTIME_ENV_VAR}: not JSON ({e})") from None
    if not isinstance(env, dict):
        raise InputError(f"{RUNTIME_ENV_VAR}: expected a JSON object (a Ray runtime_env), got {text!r}")
    return env


def connect(address: str = "auto", *, runtime_env: dict | None = None, name: str = "Ray address",
            timeout_s: float = _PROBE_S):
    """Join the Ray cluster at ``address`` and return the ``ray`` module.

    ``"auto"``: the cluster that runs here (``ray start``, or ``RAY_ADDRESS``), else a new local one in this process
    (logged). ``"HOST:PORT"`` (or ``ray://HOST:PORT`` for Ray Client): that cluster; where nothing answers, an
    :class:`~activepose.errors.InputError` naming ``name`` and the address, within :data:`CONNECT_TIMEOUT_S`.
    A process already connected keeps its cluster (another address is refused). Without Ray: an ``InputError``
    telling to install ``activepose[cluster]``. ``runtime_env``: what Ray ships to the workers (default:
    ``$ACTIVEPOSE_RAY_RUNTIME_ENV``).
    """
    if not isinstance(address, str) or not address.strip():
        raise InputError(f"{name}: expected auto or HOST:PORT, got {address!r}")
    address = address.strip()
    ray = _ray()
    env = _runtime_env(runtime_env)
    if ray.is_initialized():
        current = ray.get_runtime_context().gcs_address
        if address != "auto" and not address.startswith("ray://") and not _same_cluster(address, current):
            raise InputError(f"{name} {address}: this process is connected to the Ray cluster at {current} already")
        return ray
    found = None
    if address == "auto":
        try:
            from ray._private.services import canonicalize_bootstrap_address

            found = canonicalize_bootstrap_address("auto")
        except (ConnectionError, ImportError, AttributeError, ValueError):
            found = None
        if found is not None:
            why = _probe(*_parse(found, "address"), timeout_s)
            if why is not None:
                log.warning("the Ray cluster recorded at %s does not answer (%s); starting a local one", found, why)
                found = None
    else:
        why = _probe(*_parse(address, name), timeout_s)
        if why is not None:
            raise InputError(f"{name} {address}: no Ray cluster answers there ({why}); start one with "
                             "`ray start --head` (docs/cluster.md) or use auto")
        found = address
    kwargs = {"runtime_env": env, "logging_level": logging.WARNING}
    if found is None:
        ray.init(address="local", include_dashboard=False, **kwargs)
        log.info("no Ray cluster running here: started a local one in this process (%d CPUs)", cluster_cpus())
        return ray
    saved = {k: os.environ.get(k) for k in _CONNECT_ENV}
    os.environ.update({k: v for k, v in _CONNECT_ENV.items() if saved[k] is None})
    try:
        ray.init(address=found, **kwargs)
    except ConnectionError as e:  # AuthenticationError is one: its message says which token to copy where
        raise InputError(f"{name} {found}: could not join the Ray cluster ({' '.join(str(e).split())})") from None
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
    log.info("connected to the Ray cluster at %s (%d CPUs)", found, cluster_cpus())
    return ray


def cluster_cpus() -> int:
    """CPUs of the connected Ray cluster (0 when not connected)."""
    import ray

    return int(ray.cluster_resources().get("CPU", 0)) if ray.is_initialized() else 0


def task_gpus(device) -> float:
    """The GPUs a Ray task asks for to run on ``device`` (a ``torch.device`` or its name): 1 for CUDA, else 0 --
    the hook for spreading training: ``ray_imap(train_one, runs, num_gpus=task_gpus(device))`` puts each run on a
    node with a free GPU, which Ray then makes the task's only visible one (``cuda:0``)."""
    return 1.0 if str(getattr(device, "type", device)).startswith("cuda") else 0.0


@functools.lru_cache(maxsize=1)
def code_fingerprint() -> str:
    """Hash of the activepose sources this process runs (its ``.py`` files)."""
    root = Path(__file__).resolve().parent
    h = hashlib.sha1()
    for p in sorted(root.rglob("*.py")):
        h.update(p.relative_to(root).as_posix().encode() + b"\0" + p.read_bytes() + b"\0")
    return h.hexdigest()[:16]


def _task(fn: Callable, item, *args):
    """What one Ray task runs: ``fn(item, *args)``, with the code it ran (fingerprint, folder) and its node."""
    import ray

    return (code_fingerprint(), str(Path(__file__).resolve().parent), ray.util.get_node_ip_address()), fn(item, *args)


def _check_code(theirs: tuple, warned: set) -> None:
    """Refuse a worker that runs other activepose code; where it is this checkout on this machine, its files were
    edited during the run (logged once)."""
    fingerprint, folder, node = theirs
    mine = code_fingerprint()
    if fingerprint == mine:
        return
    here = str(Path(__file__).resolve().parent)
    if folder == here and node in _local_ips():
        if not warned:
            log.warning("activepose's sources in %s changed during this run: its Ray workers may run other code", here)
            warned.add(node)
        return
    raise InputError(f"the Ray worker on {node} runs other activepose code ({folder}, sources {fingerprint}) than "
                     f"this process ({here}, sources {mine}): install the same version on every node, or ship it "
                     f"with a runtime_env (${RUNTIME_ENV_VAR}; docs/cluster.md)")


@functools.cache
def _remote(num_cpus: float, num_gpus: float):
    import ray

    return ray.remote(num_cpus=num_cpus, num_gpus=num_gpus, max_retries=0)(_task)


def _cause(err):
    """The exception a task raised: the user's own (InputError, OSError) as it was, anything else with the
    worker's traceback (Ray's error)."""
    cause = getattr(err, "cause", None)
    if isinstance(cause, InputError | OSError):
        return cause
    text = str(err)
    if "No module named 'activepose" in text:
        return InputError("the Ray workers cannot import activepose: install it on every node, or ship it with a "
                          f"runtime_env (${RUNTIME_ENV_VAR}; docs/cluster.md)")
    return err


def ray_imap(fn: Callable, items: Iterable, *, address: str = "auto", args: tuple = (), num_cpus: float = 1,
             num_gpus: float = 0, max_in_flight: int | None = None) -> Iterator[tuple[int, Any]]:
    """``(i, fn(items[i], *args))`` for every item, one Ray task each, in the order the tasks finish.

    ``fn``: a module-level function (the workers import it by name); ``args``: shared by every task, put in
    Ray's object store once; ``num_cpus``/``num_gpus``: what each task reserves (:func:`task_gpus`);
    ``max_in_flight``: tasks submitted ahead of the results read (default: twice what the cluster runs at once),
    so a long map holds few results in memory. Connects with :func:`connect` if needed. A task's
    :class:`~activepose.errors.InputError` or ``OSError`` is raised as it was; leaving early (an error, an
    interrupt, a closed generator) cancels the tasks still running.
    """
    ray = connect(address)
    items = list(items)
    if not items:
        return
    code_fingerprint()  # of the sources as they are now
    warned: set = set()
    shared = [ray.put(a) for a in args]
    res = ray.cluster_resources()
    for kind, want in (("CPU", num_cpus), ("GPU", num_gpus)):
        if want and res.get(kind, 0) < want:  # Ray would wait for such a node forever
            raise InputError(f"each task asks for {want:g} {kind}s and the Ray cluster has {res.get(kind, 0):g}; "
                             f"start its nodes with --num-{kind.lower()}s (docs/cluster.md)")
    slots = min(res.get("CPU", 1) / num_cpus if num_cpus else len(items),
                res.get("GPU", 0) / num_gpus if num_gpus else len(items))
    window = max_in_flight or max(2 * int(slots), 2)
    remote = _remote(float(num_cpus), float(num_gpus))
    pending: dict = {}
    nxt = 0
    try:
        while nxt < len(items) or pending:
            while nxt < len(items) and len(pending) < window:
                pending[remote.remote(fn, items[nxt], *shared)] = nxt
                nxt += 1
            ready, _ = ray.wait(list(pending), num_returns=1)
            i = pending.pop(ready[0])
            try:
                theirs, value = ray.get(ready[0])
            except ray.exceptions.RayTaskError as e:
                raise _cause(e) from None
            _check_code(theirs, warned)
            yield i, value
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)


def ray_map(fn: Callable, items: Iterable, address: str = "auto", *, args: tuple = (), num_cpus: float = 1,
            num_gpus: float = 0, on_result: Callable[[int, Any], Any] | None = None,
            max_in_flight: int | None = None) -> list:
    """``[fn(item, *args) for item in items]`` over the Ray cluster at ``address``, in item order (see
    :func:`ray_imap`). ``on_result(i, value)``: called as each task finishes; what it returns is kept instead of
    the value (e.g. ``None`` once a large result is written to disk)."""
    items = list(items)
    out: list = [None] * len(items)
    for i, value in ray_imap(fn, items, address=address, args=args, num_cpus=num_cpus, num_gpus=num_gpus,
                             max_in_flight=max_in_flight):
        out[i] = on_result(i, value) if on_result is not None else value
    return out

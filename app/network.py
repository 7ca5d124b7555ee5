"""Where the operator app listens and how a browser reaches it: the host names a wildcard bind answers to, the URLs
the app prints, and the operator token read from a file or the environment rather than the command line.

A server bound to every address (``--host 0.0.0.0``, ``--host ::``) still answers only to the names a browser may
reach it by (app.origin refuses any other ``Host``: a DNS-rebinding page's). They are ``--allow-host NAME...``, or,
without it, this machine's own: its host name and its interface addresses of the bound family (Python's asyncio
binds ``::`` to IPv6 alone). The printed URLs use those names, an IPv6 literal in brackets (``http://[::1]:8080``).
"""

from __future__ import annotations

import ipaddress
import logging
import os
import re
import socket
import stat
from collections.abc import Mapping, Sequence
from pathlib import Path

from app.operators import check_token
from app.origin import WILDCARD_HOSTS, url_host

log = logging.getLogger("ajar.network")
TOKEN_ENV = "AJAR_TOKEN"
"""The environment variable the operator token is read from when neither --token nor --token-file is given."""
TOKEN_FILE_MAX_BYTES = 4096
"""[bytes] a token file larger than this is refused (a token is a short line)."""
_PROBES = {socket.AF_INET: "192.0.2.1", socket.AF_INET6: "2001:db8::1"}  # documentation addresses (RFC 5737, 3849)
_NAME = re.compile(r"[a-z0-9_]([a-z0-9_-]*[a-z0-9_])?(\.[a-z0-9_]([a-z0-9_-]*[a-z0-9_])?)*\.?")


def is_wildcard(host: str) -> bool:
    """Whether binding to ``host`` listens on every address (0.0.0.0, ::)."""
    return host in WILDCARD_HOSTS


def bind_family(host: str) -> socket.AddressFamily:
    """AF_INET6 for an IPv6 bind address (``::``, ``::1``, ``fd00::2``), else AF_INET."""
    return socket.AF_INET6 if ":" in host else socket.AF_INET


def check_host_name(name: str) -> str:
    """``name`` (lower case, an IPv6 literal unbracketed) if a browser may reach a server by it: a DNS name or an IP
    address, no port, no scheme, not a wildcard. ValueError saying what --allow-host takes otherwise."""
    bare = name.strip().lower()
    bare = bare[1:-1] if bare.startswith("[") and bare.endswith("]") else bare
    try:
        address = ipaddress.ip_address(bare)
    except ValueError:
        if len(bare) > 253 or not _NAME.fullmatch(bare):
            raise ValueError(f"--allow-host {name!r} is not a host name or an IP address: give the name (or address) "
                             "a browser reaches this machine by, without scheme or port (robot-7.lab, "
                             "192.168.1.20, fd00::2)") from None  # fmt: skip
        return bare
    if address.is_unspecified:
        raise ValueError(f"--allow-host {name!r} is the wildcard address, not one a browser reaches: name this "
                         "machine (its host name or an address of one of its interfaces)")  # fmt: skip
    return str(address)


def interface_names(family: socket.AddressFamily = socket.AF_INET) -> tuple[str, ...]:
    """This machine's addresses of ``family`` that other machines may reach it by (the one its default route leaves
    from first; loopback, link-local and unspecified ones left out), then its host name. Never raises: a lookup that
    fails (no network, a host name that does not resolve) gives fewer names, possibly none."""
    addresses: list[str] = []
    try:  # the default route's source address: a UDP connect sends nothing, it only picks the route
        if family in _PROBES:
            with socket.socket(family, socket.SOCK_DGRAM) as probe:
                probe.connect((_PROBES[family], 9))
                addresses.append(probe.getsockname()[0])
    except OSError:
        pass
    try:
        hostname = socket.gethostname()
    except OSError:
        hostname = ""
    if hostname:
        try:
            addresses += [info[4][0] for info in socket.getaddrinfo(hostname, None, family, socket.SOCK_STREAM)]
        except (OSError, UnicodeError):  # socket.gaierror is an OSError
            pass
    if family == socket.AF_INET6:
        addresses += _proc_inet6()
    names: list[str] = []
    for text in addresses:
        try:
            address = ipaddress.ip_address(text.split("%", 1)[0])
        except ValueError:
            continue
        if address.is_loopback or address.is_link_local or address.is_unspecified:
            continue
        if str(address) not in names:
            names.append(str(address))
    try:
        name = check_host_name(hostname) if hostname else ""
    except ValueError:
        name = ""
    if name and name not in names:
        names.append(name)
    return tuple(names)


def _proc_inet6() -> list[str]:
    """Linux's IPv6 interface addresses (/proc/net/if_inet6), global scope only; none elsewhere."""
    try:
        lines = Path("/proc/net/if_inet6").read_text().splitlines()
    except OSError:
        return []
    found = []
    for line in lines:
        fields = line.split()
        if len(fields) >= 4 and len(fields[0]) == 32 and fields[3] == "00":  # scope 00: global
            found.append(str(ipaddress.IPv6Address(bytes.fromhex(fields[0]))))
    return found


def allowed_hosts(bind_host: str, allow_host: Sequence[str] = ()) -> tuple[str, ...]:
    """The names (lower case, IPv6 literals unbracketed) a browser may reach a server bound to ``bind_host`` by,
    besides the loopback ones: ``allow_host`` (--allow-host) for a wildcard bind, else this machine's names and
    addresses of the bound family (:func:`interface_names`, logged); none for a server bound to one address (it
    answers to that address). ValueError for a bad name, or --allow-host without a wildcard bind."""
    if not is_wildcard(bind_host):
        if allow_host:
            raise ValueError(f"--allow-host needs a wildcard --host (0.0.0.0 or ::): a server bound to {bind_host} "
                             f"answers to {bind_host} and the loopback names only")  # fmt: skip
        return ()
    if allow_host:
        return tuple(dict.fromkeys(check_host_name(name) for name in allow_host))
    names = interface_names(bind_family(bind_host))
    log.warning("--host %s without --allow-host: browsers may reach this server by %s and the loopback names only; "
                "name the others with --allow-host NAME...", bind_host,
                ", ".join(names) if names else "no name (none of this machine's was found)")  # fmt: skip
    return names


def url_hosts(bind_host: str, allowed: Sequence[str]) -> tuple[str, ...]:
    """The hosts of the URLs to print, as URL hosts (:func:`url_host`): a wildcard bind's allowed names (the
    loopback address of its family when it has none), else the bind address."""
    if not is_wildcard(bind_host):
        return (url_host(bind_host),)
    if not allowed:
        return ("[::1]",) if bind_family(bind_host) == socket.AF_INET6 else ("127.0.0.1",)
    return tuple(url_host(name) for name in allowed)


def operator_token(token: str | None, token_file: Path | None, environ: Mapping[str, str] = os.environ) -> str | None:
    """The operator token: ``token`` (--token), else the one in ``token_file`` (--token-file; whitespace around it
    stripped), else $AJAR_TOKEN, else None (a random one per start). ValueError saying which source is wrong and
    what a token must be (app.operators.check_token)."""
    if token is not None:
        return check_token(token)
    if token_file is not None:
        return _check_from(f"--token-file {token_file}", _read_token_file(Path(token_file)))
    value = environ.get(TOKEN_ENV, "")
    if value.strip():
        return _check_from(f"${TOKEN_ENV}", value.strip())
    return None


def _check_from(source: str, token: str) -> str:
    try:
        return check_token(token)
    except ValueError as err:
        what = str(err).removeprefix("--token: ")
        raise ValueError(f"{source}: the token must be {what}") from None


def _read_token_file(path: Path) -> str:
    """The stripped text of a token file; ValueError naming the file when it is missing, not a regular file, too
    large or unreadable (a FIFO or a device would block or fill memory: not opened)."""
    try:
        info = path.stat()
    except OSError as err:
        raise ValueError(f"--token-file {path}: cannot read it ({err.strerror}); give a file holding the operator "
                         "token") from None  # fmt: skip
    if not stat.S_ISREG(info.st_mode):
        raise ValueError(f"--token-file {path}: not a regular file; give a file holding the operator token")
    if info.st_size > TOKEN_FILE_MAX_BYTES:
        raise ValueError(f"--token-file {path}: {info.st_size} bytes, over the {TOKEN_FILE_MAX_BYTES} a token file "
                         "holds; give a file holding the token alone")  # fmt: skip
    try:
        with open(path, "rb") as f:
            text = f.read(TOKEN_FILE_MAX_BYTES + 1).decode("utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise ValueError(f"--token-file {path}: cannot read it ({err}); give a file holding the operator "
                         "token") from None  # fmt: skip
    if info.st_mode & (stat.S_IRGRP | stat.S_IROTH):
        log.warning("--token-file %s is readable by other users (mode %o): chmod 600 it", path, info.st_mode & 0o777)
    return text.strip()

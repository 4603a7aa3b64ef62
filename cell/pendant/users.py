"""The pendant's operator password file: one line per operator,
``name:scrypt$<n>$<r>$<p>$<salt base64>$<hash base64>``, hashed with the standard library's
``hashlib.scrypt`` and a random 16-byte salt per entry. Each entry keeps its own cost parameters,
so raising ``login.scrypt_n`` in ``config/pendant.yaml`` applies to new entries and old ones
still verify. Written atomically (temp file + rename), mode 0600.

``cell pendant-user add NAME`` creates or replaces an entry (``cell/commands/pendant.py``).
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import os
import re
import secrets
import tempfile
from pathlib import Path

from .config import LoginSettings
from .errors import UserFileError

NAME = re.compile(r"^[A-Za-z0-9_.-]{1,32}$")
SALT_BYTES = 16
HASH_BYTES = 32


def _maxmem(n: int, r: int, p: int) -> int:
    """Memory bound for OpenSSL's scrypt: 128 r n for V plus 128 r p for B, with slack."""
    return 128 * r * (n + p + 2) + (1 << 20)


def hash_password(password: str, n: int, r: int, p: int, salt: bytes | None = None) -> str:
    """The stored form ``scrypt$n$r$p$salt$hash`` of ``password`` (a new random salt by default)."""
    salt = secrets.token_bytes(SALT_BYTES) if salt is None else salt
    h = hashlib.scrypt(password.encode("utf-8"), salt=salt, n=n, r=r, p=p, maxmem=_maxmem(n, r, p),
                       dklen=HASH_BYTES)
    b64 = lambda b: base64.b64encode(b).decode("ascii")  # noqa: E731
    return f"scrypt${n}${r}${p}${b64(salt)}${b64(h)}"


def verify_password(password: str, stored: str) -> bool:
    """Whether ``password`` matches the stored form (constant-time comparison of the hashes)."""
    try:
        kind, n, r, p, salt, h = stored.split("$")
        if kind != "scrypt":
            return False
        n, r, p = int(n), int(r), int(p)
        salt, h = base64.b64decode(salt, validate=True), base64.b64decode(h, validate=True)
    except (ValueError, TypeError):
        return False
    got = hashlib.scrypt(password.encode("utf-8"), salt=salt, n=n, r=r, p=p, maxmem=_maxmem(n, r, p),
                         dklen=len(h))
    return hmac.compare_digest(got, h)


def read_users(path: str | Path) -> dict[str, str]:
    """``{name: stored hash}`` from the file; a missing file is no users.

    Raises
    ------
    UserFileError
        A line that is not ``name:scrypt$...``.
    """
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        return {}
    except OSError as e:
        raise UserFileError(f"cannot read the pendant's password file {p}: {e}") from None
    out: dict[str, str] = {}
    for i, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        name, sep, stored = line.partition(":")
        if not sep or not NAME.match(name) or not stored.startswith("scrypt$"):
            raise UserFileError(f"{p}:{i}: not a 'name:scrypt$...' entry")
        out[name] = stored
    return out


def write_users(path: str | Path, users: dict[str, str]) -> None:
    """Replace the file with ``users`` (atomic rename, mode 0600)."""
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=".pendant-users-", dir=p.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write("# cell pendant operators: name:scrypt$n$r$p$salt$hash (cell pendant-user add NAME)\n")
            for name in sorted(users):
                f.write(f"{name}:{users[name]}\n")
        os.chmod(tmp, 0o600)
        os.replace(tmp, p)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def add_user(path: str | Path, name: str, password: str, login: LoginSettings) -> bool:
    """Create or replace ``name``'s entry; ``True`` if it replaced one.

    Raises
    ------
    UserFileError
        A name outside ``[A-Za-z0-9_.-]{1,32}`` or a password shorter than
        ``login.min_password_length``.
    """
    if not NAME.match(name or ""):
        raise UserFileError("an operator name may use letters, digits, '-', '_' and '.' (at most 32)")
    if len(password) < login.min_password_length:
        raise UserFileError(f"the password must have at least {login.min_password_length} characters")
    users = read_users(path)
    existed = name in users
    users[name] = hash_password(password, login.scrypt_n, login.scrypt_r, login.scrypt_p)
    write_users(path, users)
    return existed


def remove_user(path: str | Path, name: str) -> bool:
    """Drop ``name``'s entry; ``True`` if there was one."""
    users = read_users(path)
    if users.pop(name, None) is None:
        return False
    write_users(path, users)
    return True


class Authenticator:
    """Checks a login against the password file, re-read when it changes (an operator added
    with ``cell pendant-user add`` can log in without a restart).

    Parameters
    ----------
    login : LoginSettings
    """

    def __init__(self, login: LoginSettings):
        self.login = login
        self.path = Path(login.users_file)
        self._stamp: tuple | None = None
        self._users: dict[str, str] = {}
        # an unknown name costs one scrypt too, so timing does not tell which names exist
        self._dummy = hash_password(secrets.token_hex(8), login.scrypt_n, login.scrypt_r, login.scrypt_p)

    def users(self) -> dict[str, str]:
        try:
            st = self.path.stat()
            stamp = (st.st_mtime_ns, st.st_size, st.st_ino)
        except FileNotFoundError:
            stamp = None
        if stamp != self._stamp:
            self._users = read_users(self.path) if stamp else {}
            self._stamp = stamp
        return self._users

    def check(self, name: str, password: str) -> bool:
        stored = self.users().get(name) if isinstance(name, str) else None
        ok = verify_password(password if isinstance(password, str) else "", stored or self._dummy)
        return ok and stored is not None

"""The key the bridge and the target share (docs/protocol.md, "Key handling").

Read from a file only its owner may access, kept in memory only as one HMAC-SHA256
subkey per direction (protocol.py tags every packet with it), never printed.
"""

import hmac
import os
import secrets

from ..inputs import InputError, read_bytes

# The shared key: at least 256 bits of secret (64 hex digits from `secrets.token_hex(32)`),
# at most a page, in a file only its owner may read (docs/protocol.md, "Key handling").
KEY_MIN_BYTES = 32
KEY_MAX_BYTES = 4096


class KeyFileError(ValueError):
    """The key file cannot be used (said in one line)."""


class LinkKey:
    """The shared secret, as one HMAC-SHA256 subkey per direction; never printed."""

    def __init__(self, secret):
        secret = bytes(secret)
        if len(secret) < KEY_MIN_BYTES:
            raise KeyFileError(f'a key needs at least {KEY_MIN_BYTES} bytes, got {len(secret)}')
        self._sub = (hmac.digest(secret, b'PFRB v2 host to target', 'sha256'),
                     hmac.digest(secret, b'PFRB v2 target to host', 'sha256'))

    def tag(self, body, sender):
        return hmac.digest(self._sub[sender], body, 'sha256')

    def __repr__(self):
        return 'LinkKey(<secret>)'

    @classmethod
    def generate(cls):
        """Return a fresh random key (as `secrets.token_hex(32)`, which the docs use)."""
        return cls(secrets.token_hex(32).encode())


def load_key(path):
    """Read the shared key from `path`; raise KeyFileError saying why it is unusable.

    Refused: no path, and what inputs.read_bytes refuses of a private file (missing,
    unreadable, not a regular file: a FIFO or device would block or never end; readable
    or writable by group or others; longer than KEY_MAX_BYTES), checked on the opened
    descriptor so the file cannot be swapped between them; then a key shorter than
    KEY_MIN_BYTES after stripping surrounding whitespace.
    """
    if not path:
        raise KeyFileError('no key file given: the link to the target needs a shared key '
                           '(docs/protocol.md, "Key handling")')
    try:
        secret = read_bytes(path, 'key file', KEY_MAX_BYTES, private=True).strip()
    except InputError as e:
        raise KeyFileError(str(e)) from None
    if len(secret) < KEY_MIN_BYTES:
        raise KeyFileError(f'key file {path} holds {len(secret)} bytes, fewer than the '
                           f'{KEY_MIN_BYTES} a key needs')
    return LinkKey(secret)


def write_key_file(path):
    """Create `path` (mode 0600, must not exist) holding a fresh key; return the key."""
    text = secrets.token_hex(32).encode()
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, 'wb') as f:
        f.write(text + b'\n')
    return LinkKey(text)

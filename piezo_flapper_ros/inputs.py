"""Files and names from outside, checked before use: one line on a refusal (issue 22).

Every tool and node reads its input files through here, so a FIFO or a device given as
a file is refused before anything opens it (a FIFO opened for reading blocks until a
writer comes, /dev/zero never ends), text must be UTF-8, YAML must parse and an empty
file is said to be empty. No rclpy here: the tools use it without ROS.
"""

import os
import re
import stat

# Larger than any parameter, scenario or metadata file of this project by far, small
# enough that reading one never costs the host its memory.
MAX_TEXT_BYTES = 16 * 1024 * 1024

# What a scenario or run name may be: it names a folder under --out.
NAME = re.compile(r'[A-Za-z0-9][A-Za-z0-9_.-]{0,99}')


class InputError(ValueError):
    """A file or name from outside that cannot be used; str() is the one-line reason."""


def _kind(mode):
    for test, name in ((stat.S_ISFIFO, 'a FIFO'), (stat.S_ISCHR, 'a character device'),
                       (stat.S_ISBLK, 'a block device'), (stat.S_ISSOCK, 'a socket'),
                       (stat.S_ISDIR, 'a directory')):
        if test(mode):
            return name
    return 'not a regular file'


def check_file(path, what='file', max_bytes=MAX_TEXT_BYTES):
    """Return path if it names a regular file (of at most max_bytes; None: any size)."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise InputError(f'{what} {path}: cannot read: no such file') from None
    except OSError as e:
        raise InputError(f'{what} {path}: cannot read: {e.strerror}') from None
    if not stat.S_ISREG(st.st_mode):
        raise InputError(f'{what} {path}: {_kind(st.st_mode)}, not a regular file')
    if max_bytes is not None and st.st_size > max_bytes:
        raise InputError(f'{what} {path}: {st.st_size} bytes, more than the '
                         f'{max_bytes} a file here may hold')
    return path


def read_bytes(path, what='file', limit=MAX_TEXT_BYTES, private=False):
    """Return the bytes of a regular file, at most limit; raise InputError otherwise.

    private=True also refuses a file that group or others may access (a key file).
    """
    check_file(path, what)
    try:
        # Non-blocking: a FIFO swapped in after the check must not hang the open.
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except OSError as e:
        raise InputError(f'{what} {path}: cannot read: {e.strerror}') from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise InputError(f'{what} {path}: {_kind(st.st_mode)}, not a regular file')
        if private and st.st_mode & 0o077:
            # On the opened descriptor: the file cannot be swapped after the check.
            raise InputError(f'{what} {path}: mode {stat.S_IMODE(st.st_mode):04o}, group or '
                             'others may access it (chmod 600)')
        with os.fdopen(fd, 'rb', closefd=False) as f:
            data = f.read(limit + 1)
    except OSError as e:
        raise InputError(f'{what} {path}: cannot read: {e.strerror}') from None
    finally:
        os.close(fd)
    if len(data) > limit:
        raise InputError(f'{what} {path}: more than {limit} bytes')
    return data


def read_text(path, what='file'):
    """Return the UTF-8 text of a regular file; raise InputError otherwise."""
    data = read_bytes(path, what)
    try:
        return data.decode('utf-8')
    except UnicodeDecodeError as e:
        line = data[:e.start].count(b'\n') + 1
        raise InputError(f'{what} {path}: not UTF-8 text (byte 0x{data[e.start]:02x} at '
                         f'line {line})') from None


def load_yaml(path, what='file', loader=None, empty_ok=False):
    """Return the YAML document of a file; raise InputError (one line) otherwise."""
    import yaml
    text = read_text(path, what)
    if not text.strip() and not empty_ok:
        raise InputError(f'{what} {path}: empty')
    try:
        data = yaml.load(text, Loader=loader or yaml.SafeLoader)
    except yaml.YAMLError as e:
        mark = getattr(e, 'problem_mark', None)
        at = f' line {mark.line + 1} column {mark.column + 1}' if mark else ''
        problem = getattr(e, 'problem', None) or str(e).splitlines()[0]
        raise InputError(f'{what} {path}{at}: not valid YAML: {problem}') from None
    if data is None and not empty_ok:
        raise InputError(f'{what} {path}: empty (no YAML document, comments only)')
    return data


def check_name(name, what='name'):
    """Return name if it may name a file or folder (NAME); raise InputError otherwise."""
    if not isinstance(name, str) or not NAME.fullmatch(name):
        raise InputError(f'{what} {name!r}: expected 1-100 letters, digits, _ . - '
                         '(not starting with . _ or -)')
    return name


# A ROS namespace as rcl accepts it: segments of letters, digits and _, not starting with
# a digit, joined by / (leading / optional here, '' for none); a parameter file's
# wildcards * and ** count as segments (identify/tune --target '/**').
_SEGMENT = r'([A-Za-z_][A-Za-z0-9_]*|\*\*?)'
NAMESPACE = re.compile(rf'/?({_SEGMENT}(/{_SEGMENT})*)?/?')


def check_namespace(ns, what='namespace'):
    """Return ns if it is a ROS namespace ('' included); raise InputError otherwise."""
    if ns is None:
        return ns
    if not isinstance(ns, str) or len(ns) > 200 or not NAMESPACE.fullmatch(ns):
        raise InputError(f'{what} {ns!r}: expected a ROS namespace, segments of letters, '
                         'digits and _ joined by /')
    return ns

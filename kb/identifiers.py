"""The one rule for the uids that name environments, robots, maps and tokens."""

from __future__ import annotations

import re

from kb.errors import BadInput

#: Always matched whole (``fullmatch``): ``$`` would also match before a final newline.
UID_PATTERN = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def check_uid(uid: object, what: str = "uid") -> str:
    """Return ``uid`` if it is a safe identifier (letters, digits, ``.``, ``_``, ``-``).

    Raises
    ------
    BadInput
        It is not a string, is empty or too long, or has any other character.
    """
    if not isinstance(uid, str) or not UID_PATTERN.fullmatch(uid):
        raise BadInput(f"{what} {uid!r} is not valid: use 1 to 128 letters, digits, '.', '_' or '-', "
                       "starting with a letter or digit", code="bad_uid")
    return uid

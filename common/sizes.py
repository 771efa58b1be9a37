"""The largest message the platoon's wire accepts: one number that the codec (common/wire.py),
the sessions' receive limit (common/zenoh_bus.py) and the router's (common/credentials.py)
share, here apart from the codec so that a process that only routes (common/router.py) does
not import numpy for it."""

MAX_PAYLOAD = 64 * 1024  # bytes, checksum included; anything larger is refused unread

"""Zenoh key expressions of every stream, in one place.

Layout (DESIGN.md "Shape"; one key space per bridge and camera)::

    bridgecam/<bridge>/<camera>/frames              full frames            (capture -> detect)
    bridgecam/<bridge>/<camera>/rois                region-of-interest frames
    bridgecam/<bridge>/<camera>/roi_requests        where to cut ROIs      (detect -> capture)
    bridgecam/<bridge>/<camera>/corners             corner observations    (detect -> compensate)
    bridgecam/<bridge>/<camera>/displacements       displacement records   (compensate -> store, view)
    bridgecam/<bridge>/<camera>/motion              camera motion records
    bridgecam/<bridge>/<camera>/events              events (alarms, lost targets, rejected messages)
    bridgecam/<bridge>/<camera>/health/<service>    health records of each service
    bridgecam/<bridge>/<camera>/thumbnails          ~1 Hz JPEG thumbnails  (capture -> view)
    bridgecam/<bridge>/<camera>/history             store's history queryable
    bridgecam/<bridge>/<camera>/roi_fetch           capture's queryable: more pixels of a frame it still holds
    bridgecam/<bridge>/<camera>/@live/<service>/<instance>   liveliness tokens (DESIGN.md rule 9)

Ids (bridge, camera, service, instance) must be single key chunks and Parquet partition values: they are
checked against :data:`ID_PATTERN` (the same pattern as :data:`bridgecam.schemas.site.ID`). ``@live`` is a
verbatim chunk (it starts with ``@``), so ``bridgecam/**`` subscriptions do not match liveliness keys.
"""

from __future__ import annotations

from dataclasses import dataclass

from bridgecam.schemas.ids import ID_PATTERN

PREFIX = "bridgecam"
LIVE_CHUNK = "@live"

STREAMS = (
    "frames",
    "rois",
    "roi_requests",
    "corners",
    "displacements",
    "motion",
    "events",
    "health",
    "thumbnails",
    "history",
    "roi_fetch",
)
"""Stream names: the key chunk after ``<bridge>/<camera>``."""

STREAM_SCHEMA = {
    "frames": "frame",
    "rois": "roi_frame",
    "roi_requests": "roi_request",
    "corners": "corners",
    "displacements": "displacements",
    "motion": "motion",
    "events": "events",
    "health": "health",
    "thumbnails": "thumbnail",
}
"""The message schema (:data:`bridgecam.schemas.messages.SCHEMAS` key) carried by each published stream."""


class InvalidKeyError(ValueError):
    """An id that cannot be a key chunk, or a key that is not a bridgecam key."""


def validate_id(value: str, what: str = "id") -> str:
    """Return ``value`` if it is a valid id chunk, else raise :class:`InvalidKeyError` naming ``what``."""
    if not isinstance(value, str) or not ID_PATTERN.match(value):
        raise InvalidKeyError(
            f"{what} {value!r} is not a valid id: 1-64 characters of letters, digits, '_', '.', '-', "
            "starting with a letter or digit"
        )
    return value


def _check_stream(stream: str) -> str:
    if stream not in STREAMS:
        raise InvalidKeyError(f"unknown stream {stream!r}; one of {STREAMS}")
    return stream


@dataclass(frozen=True)
class Keys:
    """Keys of one bridge and camera. ``Keys("b01", "cam0").corners == "bridgecam/b01/cam0/corners"``."""

    bridge: str
    camera: str

    def __post_init__(self) -> None:
        validate_id(self.bridge, "bridge")
        validate_id(self.camera, "camera")

    @property
    def base(self) -> str:
        return f"{PREFIX}/{self.bridge}/{self.camera}"

    def stream(self, name: str) -> str:
        """Key of stream ``name`` (for ``health`` the wildcard over services)."""
        if _check_stream(name) == "health":
            return self.health()
        return f"{self.base}/{name}"

    @property
    def frames(self) -> str:
        return f"{self.base}/frames"

    @property
    def rois(self) -> str:
        return f"{self.base}/rois"

    @property
    def roi_requests(self) -> str:
        return f"{self.base}/roi_requests"

    @property
    def corners(self) -> str:
        return f"{self.base}/corners"

    @property
    def displacements(self) -> str:
        return f"{self.base}/displacements"

    @property
    def motion(self) -> str:
        return f"{self.base}/motion"

    @property
    def events(self) -> str:
        return f"{self.base}/events"

    @property
    def thumbnails(self) -> str:
        return f"{self.base}/thumbnails"

    @property
    def roi_fetch(self) -> str:
        """Capture's queryable for more pixels of a frame it still holds (a jump outside the sent regions)."""
        return f"{self.base}/roi_fetch"

    @property
    def query(self) -> str:
        """The store's history queryable."""
        return f"{self.base}/history"

    def health(self, service: str | None = None) -> str:
        """Health key of ``service``; with None the wildcard over all services of this camera."""
        return f"{self.base}/health/{'*' if service is None else validate_id(service, 'service')}"

    def live(self, service: str | None = None, instance: str | None = None) -> str:
        """Liveliness token key; None parts become ``*`` (a pattern for liveliness subscriptions)."""
        s = "*" if service is None else validate_id(service, "service")
        i = "*" if instance is None else validate_id(instance, "instance")
        return f"{self.base}/{LIVE_CHUNK}/{s}/{i}"

    @property
    def all(self) -> str:
        """Every published stream of this camera (does not match liveliness keys)."""
        return f"{self.base}/**"


def all_bridges(stream: str) -> str:
    """Wildcard over every bridge and camera: ``all_bridges("displacements") == "bridgecam/*/*/displacements"``."""
    if _check_stream(stream) == "health":
        return f"{PREFIX}/*/*/health/*"
    return f"{PREFIX}/*/*/{stream}"


def all_live() -> str:
    """Liveliness pattern over every service of every bridge."""
    return f"{PREFIX}/*/*/{LIVE_CHUNK}/*/*"


@dataclass(frozen=True)
class ParsedKey:
    """A concrete bridgecam key split into its parts; ``service``/``instance`` only for health and liveliness."""

    bridge: str
    camera: str
    stream: str  # one of STREAMS, or "@live"
    service: str | None = None
    instance: str | None = None

    @property
    def keys(self) -> Keys:
        return Keys(self.bridge, self.camera)


def parse_key(key: str) -> ParsedKey:
    """Split a concrete key (e.g. a sample's ``key_expr``); raise InvalidKeyError if it is not ours."""
    parts = str(key).split("/")
    if len(parts) < 4 or parts[0] != PREFIX:
        raise InvalidKeyError(f"{key!r} is not a bridgecam key")
    bridge, camera, stream, rest = validate_id(parts[1], "bridge"), validate_id(parts[2], "camera"), parts[3], parts[4:]
    if stream == LIVE_CHUNK:
        if len(rest) != 2:
            raise InvalidKeyError(f"{key!r}: liveliness keys end with <service>/<instance>")
        return ParsedKey(bridge, camera, stream, validate_id(rest[0], "service"), validate_id(rest[1], "instance"))
    _check_stream(stream)
    if stream == "health":
        if len(rest) != 1:
            raise InvalidKeyError(f"{key!r}: health keys end with <service>")
        return ParsedKey(bridge, camera, stream, validate_id(rest[0], "service"))
    if rest:
        raise InvalidKeyError(f"{key!r}: unexpected chunks after {stream!r}")
    return ParsedKey(bridge, camera, stream)

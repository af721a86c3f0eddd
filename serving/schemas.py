"""The HTTP API's request and response models (pydantic) and the per-request limits.

Strict JSON types: ``true`` or ``"2"`` are not numbers, floats are not item ids (float64
holds ids exactly only up to 2^53), non-finite numbers are refused.
"""

from __future__ import annotations

from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field

MAX_BATCH = 1024
"""Most states in one request."""
MAX_EXCLUDE = 1024
"""Most item ids in one ``exclude`` list."""
MAX_NEIGHBOURS = 1 << 18
"""Most neighbours one request may fetch from the index (states x queries x fetched)."""

MAX_PATH_BYTES = 4096
"""Longest bundle path ``POST /v1/admin/reload`` takes (Linux's PATH_MAX)."""

MAX_FEEDBACK = 1024
"""Most feedback events in one ``POST /v1/feedback``."""
MAX_ID_LENGTH = 256
"""Longest ``user_id`` / ``session_id`` / ``request_id`` / string item id accepted."""

# strict: JSON numbers only (``true`` or ``"2"`` are refused, not read as 1.0 / 2)
FiniteFloat = Annotated[float, Field(allow_inf_nan=False, strict=True)]
# exact int64 ids: strict (no floats, which hold ids exactly only up to 2^53); a string-id
# catalog's ids are strings
ItemId = Annotated[int, Field(strict=True, ge=-(2**63), le=2**63 - 1)]
ItemKey = Annotated[str, Field(min_length=1, max_length=MAX_ID_LENGTH)]
ExcludeList = Annotated[list[ItemId | ItemKey], Field(max_length=MAX_EXCLUDE)]
ClientId = Annotated[str, Field(min_length=1, max_length=MAX_ID_LENGTH)]


class RecommendRequest(BaseModel):
    """One state (``state``) or a batch (``states``); ``exclude`` are item ids never to show."""

    model_config = ConfigDict(extra="forbid")

    state: list[FiniteFloat] | None = Field(
        default=None, description="The user's state, a list of state_dim finite numbers.")
    states: list[list[FiniteFloat]] | None = Field(
        default=None, description="A batch of states (instead of `state`).",
        max_length=MAX_BATCH)
    m: Annotated[int, Field(strict=True, ge=1)] | None = Field(
        default=None, description="Slate size, a JSON integer (1..k; default: the bundle's m).")
    exclude: ExcludeList | list[ExcludeList] | None = Field(
        default=None, description="Item ids not to recommend (integers, or strings for a "
                                  "catalog with string ids): one list for `state`, or one "
                                  "list per row of `states` (or one list for every row); at "
                                  f"most {MAX_EXCLUDE} per list.")
    user_id: ClientId | None = Field(default=None, description="The client's user id; logged "
                                                               "with the decision.")
    session_id: ClientId | None = Field(default=None, description="The client's session id; "
                                                                  "logged with the decision.")


class RecommendResponse(BaseModel):
    """The slate(s); lists of lists when the request had ``states``."""

    request_id: str | list[str]
    """The id of each slate, to send its feedback with (``POST /v1/feedback``)."""
    items: list[int | str] | list[list[int | str]]
    """The catalog's item ids (strings for a catalog with string ids)."""
    scores: list[float | None] | list[list[float | None]]
    """Selection Q of each slate item; null where the network gave no finite score."""
    candidates: list[int | str] | list[list[int | str]]
    candidate_scores: list[float | None] | list[list[float | None]]
    slate_pscore: float | list[float]
    pscore_item_position: list[float] | list[list[float]]
    excluded_unknown: int | list[int]
    """How many ``exclude`` ids the served catalog does not hold (ignored; e.g. retired)."""
    model_version: str
    index_version: str


class Feedback(BaseModel):
    """The user's response to one served slate."""

    model_config = ConfigDict(extra="forbid")

    request_id: ClientId = Field(description="The slate's `request_id` from /v1/recommend.")
    clicks: list[Annotated[int, Field(strict=True, ge=0, le=1)]] | None = Field(
        default=None, description="0/1 per slate position, in slate order.", max_length=1024)
    reward: FiniteFloat | None = Field(default=None, description="The decision's reward "
                                                                 "(default: the number of "
                                                                 "clicks).")


class FeedbackRequest(BaseModel):
    """One feedback event (the fields of :class:`Feedback`) or a batch (``feedback``)."""

    model_config = ConfigDict(extra="forbid")

    request_id: ClientId | None = None
    clicks: list[Annotated[int, Field(strict=True, ge=0, le=1)]] | None = Field(
        default=None, max_length=1024)
    reward: FiniteFloat | None = None
    feedback: list[Feedback] | None = Field(default=None, max_length=MAX_FEEDBACK,
                                            description="A batch of feedback events.")

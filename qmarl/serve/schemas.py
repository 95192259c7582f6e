"""The request bodies of ``POST /act`` and ``/act_batch`` (pydantic: the FastAPI routes and the
OpenAPI schema, docs/openapi.json)."""

from __future__ import annotations

from pydantic import BaseModel, Field

__all__ = ["ActBatchRequest", "ActRequest"]


class ActRequest(BaseModel):
    observation: list[float]
    agent: str | None = Field(None, description="PettingZoo agent id", examples=["amr_0"])


class ActBatchRequest(BaseModel):
    observations: list[list[float]]
    agents: list[str] | None = Field(
        None, description="PettingZoo agent ids, one per observation", examples=[["amr_0", "amr_1"]]
    )

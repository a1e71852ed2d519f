"""Request dependencies: the routers get the typed application state from here, never from globals."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request

from service.state import AppState


def get_state(request: Request) -> AppState:
    return request.app.state.service


State = Annotated[AppState, Depends(get_state)]

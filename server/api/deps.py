"""Dependencies shared by the routers (the app's state, not module globals)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Request
from markdown_it import MarkdownIt

from server.db import Database

# html=False: raw HTML in a protocol text is shown as text, never passed to the page (stored XSS,
# issue 13); markdown-it's link check still refuses javascript:, vbscript:, file: and data: links.
_md = MarkdownIt("commonmark", {"html": False}).enable("table")


def render_markdown(text: str) -> str:
    """Protocol texts are the experimenter's own Markdown, without raw HTML; rendered once per request."""
    return _md.render(text)


def get_db(request: Request) -> Database:
    return request.app.state.db


DbDep = Annotated[Database, Depends(get_db)]

"""The participant's JSON API (docs/protocol.md, "Participant flow") and their links."""

from __future__ import annotations

import asyncio
import hmac
import html
from typing import Annotated

from fastapi import APIRouter, Path, Request
from fastapi.responses import HTMLResponse, RedirectResponse
from sqlalchemy import select

from server.api.deps import DbDep, render_markdown
from server.api.schemas import (
    INT32_MAX,
    AnswersIn,
    ClientMeasurementsIn,
    ClientStoredOut,
    ConsentIn,
    DemographicsIn,
    ErrorOut,
    InstructionsIn,
    ParticipantState,
    WithdrawIn,
)
from server.db import queries, rights
from server.db.models import Participant, Study, utcnow
from server.i18n import N_, choose_language, shipped, translate
from server.runtime import flow
from server.web_files import WEB_DIR, message_page

router = APIRouter(tags=["participant"])
JOIN_COOKIE = "ms_join"  # the participant tokens of this browser's first visits ("."-joined)
JOIN_COOKIE_TOKENS = 8  # a shared lab computer: the last few participants who joined on it
JOIN_COOKIE_MAX_AGE_S = 30 * 24 * 3600
# a returning id without its browser's proof: words that do not tell whether the id takes part
CANNOT_OPEN_TITLE = N_("This link cannot be opened here")
CANNOT_OPEN_TEXT = N_("The study cannot be opened in this browser with this link. If you have started the study "
                      "before, please continue in the browser you started in, or go to the address your browser "
                      "showed then (it contains /p/ and a long code). Otherwise, please contact the researchers "
                      "through the platform that sent you here.")
_ERRORS = {404: {"model": ErrorOut}, 409: {"model": ErrorOut}, 410: {"model": ErrorOut}, 422: {"model": ErrorOut}}


def _participant(s, token: str) -> Participant:
    p = queries.participant_by_token(s, token)
    if p is None:
        raise flow.FlowError(404, "unknown_token", "This link is not valid.")
    return p


def _page(lang: str, title: str, message: str, *, status_code: int) -> HTMLResponse:
    """A server-made page for a participant, in `lang` (the catalogue's words)."""
    return message_page(translate(lang, title), translate(lang, message), status_code=status_code, lang=lang)


def _visitor_language(request: Request, offered: list[str] | None = None, default: str = "en") -> str:
    """The language of a visitor who is not (yet) a participant: the link's ?lang=, else the browser's
    Accept-Language, among `offered` (the shipped catalogues when no protocol is known)."""
    return choose_language(offered or list(shipped()), default, lang_param=request.query_params.get("lang"),
                           accept_language=request.headers.get("accept-language"))


# the page's own words in web/participant/index.html, written there in English: the server writes them in
# the participant's language (and <html lang>), so a page without JavaScript, or before it ran, is in it too
PAGE_WORDS = (N_("Driving study"), N_("Withdraw from the study"), N_("Loading…"), N_("Please turn on JavaScript"),
              N_("This study runs in your web browser and needs JavaScript. Please turn it on, or open the link "
                 "in another modern browser."))


def participant_html(lang: str) -> str:
    """web/participant/index.html in `lang`."""
    text = (WEB_DIR / "participant" / "index.html").read_text(encoding="utf-8")
    text = text.replace('<html lang="en">', f'<html lang="{html.escape(lang)}">', 1)
    for msgid in PAGE_WORDS:
        text = text.replace(f">{msgid}<", f">{html.escape(translate(lang, msgid))}<")
    return text


def _state(p: Participant) -> ParticipantState:
    return ParticipantState.model_validate(flow.state(p, render_markdown))


@router.get("/api/p/{token}/state", response_model=ParticipantState, responses=_ERRORS)
def get_state(token: str, db: DbDep, request: Request) -> ParticipantState:
    with db.session() as s:
        p = _participant(s, token)
        p.last_seen_at = utcnow()
        if p.language is None:  # a page that did not load /p/{token} first (a client of the API): its browser's
            flow.choose_for(p, accept_language=request.headers.get("accept-language"))
        return _state(p)


@router.post("/api/p/{token}/consent", response_model=ParticipantState, responses=_ERRORS)
def post_consent(token: str, body: ConsentIn, db: DbDep) -> ParticipantState:
    with db.session() as s:
        p = _participant(s, token)
        flow.consent(s, p, body.agree)
        s.flush()
        return _state(p)


@router.post("/api/p/{token}/demographics", response_model=ParticipantState, responses=_ERRORS)
def post_demographics(token: str, body: DemographicsIn, db: DbDep) -> ParticipantState:
    with db.session() as s:
        p = _participant(s, token)
        flow.demographics(s, p, gender=body.gender, age=body.age, driving_licence=body.driving_licence)
        s.flush()
        return _state(p)


@router.post("/api/p/{token}/instructions", response_model=ParticipantState, responses=_ERRORS)
def post_instructions(token: str, body: InstructionsIn, db: DbDep) -> ParticipantState:
    with db.session() as s:
        p = _participant(s, token)
        flow.instructions_read(s, p)
        s.flush()
        return _state(p)


@router.post("/api/p/{token}/answers", response_model=ParticipantState, responses=_ERRORS)
def post_answers(token: str, body: AnswersIn, db: DbDep) -> ParticipantState:
    with db.session() as s:
        p = _participant(s, token)
        flow.answer(s, p, trial_index=body.trial_index, q1=body.q1, q2=body.q2,
                    response_time_s=body.response_time_s)
        s.flush()
        return _state(p)


@router.post("/api/p/{token}/withdraw", response_model=ParticipantState, responses=_ERRORS)
async def post_withdraw(token: str, body: WithdrawIn, request: Request) -> ParticipantState:
    """The participant withdraws, at any step. A running drive is stopped first (stored aborted by
    its worker, the socket closed with 4411); then the protocol's `rights.on_withdraw` deletes their
    data or flags it. Withdrawing again answers the same state."""
    db = request.app.state.db

    def lookup() -> tuple[int, bool]:
        with db.session() as s:
            p = _participant(s, token)
            return p.id, p.withdrawn_at is not None or p.data_deleted_at is not None

    pid, gone = await asyncio.to_thread(lookup)

    def commit() -> ParticipantState:
        with db.session() as s:
            p = _participant(s, token)
            rights.withdraw(s, p, on_withdraw=flow.protocol_of(p).rights.on_withdraw)
            s.flush()
            return _state(p)

    sessions = request.app.state.sessions
    async with sessions.leaving(pid):  # no next drive begins between the stop and the commit
        if not gone:
            await sessions.stop(pid, "the participant withdrew")
        return await asyncio.to_thread(commit)


@router.post("/api/p/{token}/trials/{trial_index}/client", response_model=ClientStoredOut, status_code=201,
             responses={**_ERRORS, 404: {"model": ErrorOut}})
def post_client(token: str, trial_index: Annotated[int, Path(ge=0, le=INT32_MAX)], body: ClientMeasurementsIn,
                db: DbDep) -> ClientStoredOut:
    """The page's own measurements of a drive that has ended, stored once with its trial."""
    with db.session() as s:
        p = _participant(s, token)
        if p.step in (flow.WITHDRAWN, flow.REMOVED):
            raise flow.FlowError(410, "finished", "this participant has left the study", p.step)
        trial = queries.trial_by_index(s, p, trial_index)
        if trial is None:
            raise flow.FlowError(404, "unknown_trial", f"trial {trial_index} was not driven", p.step)
        if trial.outcome is None:
            raise flow.FlowError(409, "not_ended", f"trial {trial_index} has not ended yet", p.step)
        values = body.model_dump(exclude={"focus_events", "clock_pings", "frame_hist"})
        events = [e.model_dump() for e in body.focus_events]
        try:
            rights.store_client(s, trial, values, events, clock_pings=[c.model_dump() for c in body.clock_pings],
                                frame_hist=body.frame_hist)
        except rights.AlreadyRecorded as exc:
            raise flow.FlowError(409, "already_recorded", str(exc), p.step) from None
        return ClientStoredOut(trial_index=trial_index, stored=True)


# --- links ------------------------------------------------------------------------------------

@router.get("/p/{token}", response_class=HTMLResponse, include_in_schema=False)
def participant_page(token: str, db: DbDep, request: Request):
    with db.session() as s:
        p = queries.participant_by_token(s, token)
        if p is None:
            return _page(_visitor_language(request), N_("Link not valid"),
                         N_("This link is not valid. Please check the link you were given."), status_code=404)
        # a single-use link's first visit decides the language (?lang=, else the browser's); later ones keep it
        if p.language is None:
            flow.choose_for(p, lang_param=request.query_params.get("lang"),
                            accept_language=request.headers.get("accept-language"))
        lang = flow.language_of(p)
    return HTMLResponse(participant_html(lang), headers={"Cache-Control": "no-store"})


def _human_alpha(raw: str | None, simulated: bool) -> float | None | str:
    """The `human_alpha` query parameter: None when absent, the number, or why it is refused."""
    if raw is None or raw == "":
        return None
    if not simulated:
        return "human_alpha is for simulated participants only (with simulated=1)."
    try:
        value = float(raw)
    except ValueError:
        return "human_alpha must be a number in [0, 1]."
    if not 0.0 <= value <= 1.0:
        return "human_alpha must be a number in [0, 1]."
    return value


@router.get("/join/{study_token}", include_in_schema=False)
def join(study_token: str, request: Request, db: DbDep):
    """A study-wide link: creates a participant (or finds the one with this external id)."""
    with db.session() as s:
        study = s.scalar(select(Study).where(Study.study_link_token == study_token))
        if study is None:
            return _page(_visitor_language(request), N_("Link not valid"), N_("This study link is not valid."),
                         status_code=404)
        protocol = queries.get_protocol(study)
        languages = protocol.language_settings
        lang = _visitor_language(request, languages.offered, languages.default_language)
        if study.status != "open":
            return _page(lang, N_("Study not open"), N_("This study is not taking part in new participants right "
                         "now. Please try again later."), status_code=409)
        external_id = (request.query_params.get(protocol.crowdsourcing.external_id_param) or "").strip()[:200] or None
        label = (request.query_params.get("label") or "").strip()[:200] or None
        # a bot piloting the study says so; the flag only ever removes a participant from the analysis
        simulated = request.query_params.get("simulated", "").lower() in ("1", "true", "yes")
        # a simulated participant may say its own selfishness (docs/protocol.md, GET /join/{link})
        human_alpha = _human_alpha(request.query_params.get("human_alpha"), simulated)
        if isinstance(human_alpha, str):
            return message_page("Link not valid", human_alpha, status_code=400)  # a bot's link: not translated
        p = None
        if external_id:
            p = s.scalar(select(Participant).where(Participant.study_id == study.id,
                                                   Participant.external_id == external_id))
        proofs = (request.cookies.get(JOIN_COOKIE) or "").split(".")[-JOIN_COOKIE_TOKENS:]
        if p is not None and not any(hmac.compare_digest(t.encode(), p.token.encode()) for t in proofs):
            # a returning id resumes only in the browser its first visit was in (the cookie), or
            # with its own /p/ link: the study link and an id are not enough to take over a session
            # (issue 23) the answer does not say that this id takes part: whoever tries ids learns nothing
            # from its words, only that this browser cannot open the study with it
            return _page(lang, CANNOT_OPEN_TITLE, CANNOT_OPEN_TEXT, status_code=409)
        if p is None and rights.study_full(s, study):
            # the protocol's quota of completed participants is reached: nobody new is admitted
            return _page(lang, N_("This study is full"), N_("Thank you for your interest. This study has all the "
                         "participants it needs and is not taking part in anyone new. You can close this page."),
                         status_code=409)
        if p is None:
            p = queries.create_participant(s, study, label=label, external_id=external_id, simulated=simulated,
                                           human_alpha=human_alpha)
            p.language = lang  # the protocol's fixed language, the link's ?lang=, the browser's, or the default
            queries.log_event(s, p, "joined", "study-wide link")
        token = p.token
    response = RedirectResponse(f"/p/{token}", status_code=303)
    # the proof of the first visit: HttpOnly, sent back only to this study's link
    kept = ".".join([t for t in proofs if t and t != token][-(JOIN_COOKIE_TOKENS - 1):] + [token])
    response.set_cookie(JOIN_COOKIE, kept, max_age=JOIN_COOKIE_MAX_AGE_S, path=f"/join/{study_token}",
                        httponly=True, samesite="lax", secure=request.url.scheme == "https")
    return response

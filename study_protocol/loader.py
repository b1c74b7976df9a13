"""Load and validate protocol files; errors name the file and the offending field."""

from __future__ import annotations

import hashlib
import json
import re
import tomllib
from pathlib import Path

from pydantic import ValidationError

from study_protocol.schema import LANGUAGE_TAG, Protocol
from study_protocol.texts import describe_unknown, unknown_placeholders

DEFAULT_PROTOCOL_PATH = Path(__file__).parent / "protocols" / "paper" / "protocol.toml"


class ProtocolError(ValueError):
    """A protocol file that cannot be used; the message names the file and the field."""


def _format_validation(path: Path, err: ValidationError) -> str:
    lines = [f"{path}: invalid protocol ({err.error_count()} problem(s))"]
    for e in err.errors():
        field = ".".join(str(p) for p in e["loc"]) or "(top level)"
        got = e.get("input")
        got_txt = "" if isinstance(got, dict) else f" (got {got!r})"
        lines.append(f"  - {field}: {e['msg']}{got_txt}")
    return "\n".join(lines)


def uses_screen_out(raw: dict) -> bool:
    """Whether a protocol's TOML has eligibility rules (or names a screened-out text), so that its
    screened-out text is read."""
    rules = raw.get("eligibility")
    texts = raw.get("texts")
    return (isinstance(rules, dict) and any(rules.get(k) is not None for k in ("driving_licence", "age_min", "age_max"))
            or isinstance(texts, dict) and "screened_out" in texts)


def _translated_languages(raw: dict) -> list[str]:
    """The offered languages of a protocol's TOML whose texts are `<name>.<lang>.md` (all but its source);
    a malformed section is left to the schema's errors."""
    section = raw.get("languages")
    if not isinstance(section, dict) or not isinstance(section.get("offered"), list):
        return []
    source = section.get("source", "en")
    return [lang for lang in section["offered"]
            if isinstance(lang, str) and lang != source and re.match(LANGUAGE_TAG, lang)]


def load_protocol(path: str | Path | None = None) -> Protocol:
    """Read a protocol TOML file and the Markdown texts it names (paths relative to the file)."""
    path = Path(path) if path is not None else DEFAULT_PROTOCOL_PATH
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError as exc:
        raise ProtocolError(f"{path}: protocol file not found") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ProtocolError(f"{path}: not valid TOML: {exc}") from exc
    if "text_content" in raw:
        raise ProtocolError(f"{path}: text_content: is filled from the Markdown files, not written here")
    texts = raw.get("texts", {}) if isinstance(raw.get("texts", {}), dict) else {}
    content: dict[str, str] = {}
    keys = [("consent", "consent.md"), ("instructions", "instructions.md"), ("debrief", "debrief.md")]
    if uses_screen_out(raw):
        keys.append(("screened_out", "screened_out.md"))
    for key, default in keys:
        name = texts.get(key, default)
        if not isinstance(name, str):
            continue  # the schema reports the wrong type below
        text_path = path.parent / name
        try:
            content[key] = text_path.read_text(encoding="utf-8")
        except FileNotFoundError as exc:
            raise ProtocolError(f"{path}: texts.{key}: file {text_path} not found") from exc
        unknown = unknown_placeholders(content[key])
        if unknown:  # study_protocol/texts.py: {drives}, {practice_drives}, {trials}
            raise ProtocolError(f"{text_path}: texts.{key}: {describe_unknown(unknown)}")
        # the same text in every other offered language: <name>.<lang>.md beside it (consent.de.md)
        for lang in _translated_languages(raw):
            lang_path = text_path.with_name(f"{text_path.stem}.{lang}{text_path.suffix}")
            try:
                content[f"{key}.{lang}"] = lang_path.read_text(encoding="utf-8")
            except FileNotFoundError as exc:
                raise ProtocolError(f"{path}: languages.offered: {lang!r} is offered but texts.{key} in {lang!r}, "
                                    f"file {lang_path}, is not found") from exc
            unknown = unknown_placeholders(content[f"{key}.{lang}"])
            if unknown:
                raise ProtocolError(f"{lang_path}: texts.{key} ({lang}): {describe_unknown(unknown)}")
    raw["text_content"] = content
    try:
        return Protocol.model_validate(raw)
    except ValidationError as exc:
        raise ProtocolError(_format_validation(path, exc)) from None


def protocol_from_json(text: str) -> Protocol:
    """A protocol as stored in the database (its canonical JSON)."""
    return Protocol.model_validate_json(text)


def protocol_json(protocol: Protocol) -> str:
    """Canonical JSON of a protocol, texts included: what is stored and hashed.

    The optional sections added after protocols were first stored (`dataset`, `preregistration`,
    `languages`, `pairing`; and `conditions.partners` while it is the paper's ["robot"]) are
    left out while unset, so a protocol without them has the same JSON, and hash, as before they existed."""
    data = protocol.model_dump(mode="json")
    for section in ("dataset", "preregistration", "languages", "pairing"):
        if data.get(section) is None:
            data.pop(section, None)
    if data.get("conditions", {}).get("partners") == ["robot"]:  # the paper's: left out (issue 29)
        data["conditions"].pop("partners")
    return json.dumps(data, sort_keys=True, separators=(",", ":"))


def protocol_hash(protocol: Protocol) -> str:
    """SHA-256 of the canonical JSON, so two studies can be checked to run the same protocol."""
    return hashlib.sha256(protocol_json(protocol).encode()).hexdigest()

"""What a participant does on the pages before driving, for the browser tests."""

from __future__ import annotations


def join_and_answer_demographics(page, url: str, *, gender: str = "female", age: int = 29,
                                 licence: bool = True) -> None:
    """Open the study link, agree to the consent text and answer the demographics."""
    page.goto(url)
    page.click("#consent-agree")
    page.select_option("#gender", gender)
    page.fill("#age", str(age))
    page.check("#licence-yes" if licence else "#licence-no")
    page.click("#demographics-submit")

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


def open_admin_page(browser, base: str, username: str, password: str, errors: list[str]):
    """A new admin tab, logged in through the login page (it lands on the studies list); page errors
    are appended to `errors`."""
    admin = browser.new_page(viewport={"width": 1400, "height": 900})
    admin.on("pageerror", lambda exc: errors.append(str(exc)))
    admin.goto(base + "/admin#/studies")
    admin.wait_for_url("**/admin/login**")
    admin.fill("#username", username)
    admin.fill("#password", password)
    admin.click("#login-submit")
    admin.wait_for_selector("#new-study")
    return admin

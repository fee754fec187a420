"""Exceptions with a safety meaning.

A :class:`SafetyRefusal` is an *expected* refusal (a target outside the workspace, a command
while motion is inhibited, energy outside the interlock): the skill that hit it fails with the
refusal as its reason. Any other exception escaping a skill is a FAULT (DESIGN §6).
"""

from __future__ import annotations


class SafetyRefusal(Exception):
    """A command refused by a safety check; the hardware did not receive it."""


class TargetRefused(SafetyRefusal):
    """A motion target outside the workspace envelope, past a step cap or a tool limit."""


class CommandInhibited(SafetyRefusal):
    """Motion or energy is inhibited (paused, aborted, faulted) and nothing may be commanded."""


class EnergyRefused(SafetyRefusal):
    """Energy withheld by the interlock or an on-time limit."""

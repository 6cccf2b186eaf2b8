"""
The test fixtures under their former name, for the test files that still import them so.

The fixtures live in ``test/support/fixtures.py``; new code imports ``support.fixtures``.
"""

from support.fixtures import make_delays, proportional_gain, small_scenario

__all__ = ['make_delays', 'proportional_gain', 'small_scenario']

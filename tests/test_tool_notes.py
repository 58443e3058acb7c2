"""The bus tools' figures that look alarming say what they mean, and the
guard's repeated fault lines are printed a few times, then counted."""

import logging

from ptsf_drake.tools import guard, sim_arm


def test_the_guard_prints_each_kind_of_fault_line_a_few_times(caplog):
    logger = logging.getLogger("test_tool_notes.guard")
    dut = guard._FirstFew()
    logger.addFilter(dut)
    try:
        with caplog.at_level(logging.WARNING, logger=logger.name):
            for k in range(10):
                logger.warning("status stale: none for %d ms", 20 + k)
                logger.warning("status back at utime=%d: resuming", k)
            logger.warning("nominal missing (none valid): the safe hold")
    finally:
        logger.removeFilter(dut)
    shown = [r.getMessage() for r in caplog.records]
    assert sum(m.startswith("status stale") for m in shown) == guard.SHOWN
    assert sum(m.startswith("status back") for m in shown) == guard.SHOWN
    assert shown[-1].startswith("nominal missing")  # another kind passes
    last_stale = [m for m in shown if m.startswith("status stale")][-1]
    assert last_stale.endswith("(further 'status stale:' lines not printed)")
    assert dut.counts["status stale:"] == 10  # all counted


def test_the_notes_say_whether_the_counts_are_alarming():
    assert guard.stale_status_note(0, 1e-3).startswith("none")
    note = guard.stale_status_note(72, 1e-3)
    assert note.startswith("72 stretch(es)") and "Not a safety fault" in note
    assert sim_arm.overruns_note(0, 10000).startswith("none")
    note = sim_arm.overruns_note(10000, 10000)
    assert note.startswith("10000 of 10000 periods") and "slower than real time" in note

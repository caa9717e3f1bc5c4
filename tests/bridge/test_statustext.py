"""STATUSTEXT reassembly (MAVLink 2 id / chunk_seq) as PX4 and ArduPilot send long texts."""
from bridge.statustext import CHUNK_LEN, PARTIAL_TIMEOUT_S, StatusTexts

LONG = "PreArm: EKF3 waiting for GPS config data, compass not calibrated, battery low"


def _chunks(text):
    return [text[k:k + CHUNK_LEN] for k in range(0, len(text), CHUNK_LEN)]


def test_single_frame_text_is_complete_at_once():
    st = StatusTexts()
    st.add(1.0, 6, b"Arming motors\x00\x00\x00")
    assert [(s.t_wall, s.severity, s.text) for s in st] == [(1.0, 6, "Arming motors")]


def test_chunks_with_one_id_join_into_one_text_in_sequence_order():
    st = StatusTexts()
    first, second = _chunks(LONG)
    st.add(2.0, 2, first, text_id=9, chunk_seq=0)
    assert len(st) == 0                      # a full 50-character chunk: more follows
    st.add(2.1, 2, second, text_id=9, chunk_seq=1)
    assert [s.text for s in st] == [LONG] and st.latest().t_wall == 2.0


def test_a_text_of_exactly_fifty_characters_waits_for_its_empty_terminator():
    st = StatusTexts()
    text = "x" * CHUNK_LEN
    st.add(0.0, 4, text, text_id=3, chunk_seq=0)
    st.add(0.0, 4, "", text_id=3, chunk_seq=1)
    assert [s.text for s in st] == [text]


def test_a_lost_last_chunk_still_gives_what_came_after_the_timeout_or_the_next_text():
    st = StatusTexts()
    st.add(0.0, 3, _chunks(LONG)[0], text_id=5, chunk_seq=0)
    st.add(0.5, 6, "hello")                      # not yet timed out: only the complete one
    assert [s.text for s in st] == ["hello"]
    st.add(PARTIAL_TIMEOUT_S + 0.1, 6, "later")
    assert [s.text for s in st] == ["hello", LONG[:CHUNK_LEN], "later"]
    st.add(5.0, 3, _chunks(LONG)[0], text_id=6, chunk_seq=0)
    st.add(5.1, 3, _chunks(LONG)[0], text_id=8, chunk_seq=0)   # another chunked text starts
    assert st.latest().text == LONG[:CHUNK_LEN] and st.latest().t_wall == 5.0


def test_latest_filters_by_time_and_severity():
    st = StatusTexts()
    st.add(1.0, 2, "critical")
    st.add(2.0, 6, "info")
    assert st.latest().text == "info"
    assert st.latest(max_severity=4).text == "critical"
    assert st.latest(since=1.5, max_severity=4) is None

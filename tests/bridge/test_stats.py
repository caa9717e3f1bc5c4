"""A vehicle's clock estimate and frame-loss count on a jittery, reordering link (closed-form cases)."""
import random

import pytest

from bridge.stats import MAX_ROUND_TRIP_S, ClockRate, RoundTrip, SeqLossCounter


def feed(clock: ClockRate, speedup: float, latencies, period_s: float = 0.005, t_wall0: float = 100.0):
    """Vehicle sends every period_s wall seconds (clock = speedup x wall); each frame arrives
    after its latency (wall seconds), in arrival order. Returns the last send instant."""
    arrivals = sorted((t_wall0 + k * period_s + lat, speedup * k * period_s) for k, lat in enumerate(latencies))
    for now, c in arrivals:
        clock.update(now, c)
    return arrivals[-1][0]


def test_estimate_follows_the_fastest_frame_not_the_latest():
    rng = random.Random(1)
    clock = ClockRate()
    # 3 s at speedup 4, latency 30..70 ms (wall): 50 +/- 20 ms, as the lossy-link test
    lat = [rng.uniform(0.03, 0.07) for _ in range(600)]
    now = feed(clock, 4.0, lat)
    assert clock.rate == pytest.approx(4.0, rel=0.02)
    true_now = 4.0 * (now - 100.0)
    # fastest frame: 30 ms late -> 0.12 s of vehicle time behind, within a few ms
    assert true_now - clock.estimate_fastest(now) == pytest.approx(4.0 * 0.03, abs=0.02)
    # the same instant estimated by a second vehicle with other random delays agrees to ~10 ms
    other = ClockRate()
    feed(other, 4.0, [rng.uniform(0.03, 0.07) for _ in range(600)])
    assert abs(other.estimate_fastest(now) - clock.estimate_fastest(now)) < 0.02


def test_a_stalled_clock_restarts_the_estimate():
    clock = ClockRate()
    for k in range(400):                 # 2 s wall at speedup 4, no delay
        clock.update(10.0 + k * 0.005, 4.0 * k * 0.005)
    # the simulator stalls: 0.3 s wall later its clock has advanced only 0.2 s, not 1.2 s
    clock.update(12.3, 8.0 + 0.2)
    assert clock.estimate_fastest(12.3) == pytest.approx(8.2, abs=1e-6)


def test_reordered_and_duplicated_frames_are_not_counted_lost():
    c = SeqLossCounter()
    for seq in [250, 251, 253, 252, 254, 254, 255, 0, 3, 1, 2, 4]:   # wraps at 256
        c.count(1, seq)
    assert c.lost == 0
    for seq in [5, 9, 10]:               # 6, 7, 8 never arrive
        c.count(1, seq)
    assert c.lost == 3
    c.count(2, 77)                        # another component has its own sequence
    c.count(2, 79)
    assert c.lost == 4


def test_round_trip_backs_off_on_silence_and_a_quick_answer_to_a_resend_undoes_it():
    rt = RoundTrip()
    for rtt in (0.05, 0.06, 0.05, 0.055):
        rt.sample(rtt)
    base = rt.timeout(0.1)
    assert base == pytest.approx(max(0.1, rt.srtt + 4 * rt.rttvar))
    rt.timed_out()
    rt.timed_out()
    assert rt.timeout(0.1) == pytest.approx(4 * base)
    rt.answered_resend(5.0)                       # late: maybe the first copy, slow vehicle
    assert rt.timeout(0.1) == pytest.approx(4 * base)
    rt.answered_resend(0.05)                      # at the usual round trip: a lost copy
    assert rt.timeout(0.1) == pytest.approx(2 * base)
    rt.answered_resend(0.05)
    rt.answered_resend(0.05)
    assert rt.timeout(0.1) == pytest.approx(base)  # never below no back-off
    for _ in range(10):
        rt.timed_out()
    assert rt.timeout(0.1) == MAX_ROUND_TRIP_S
    assert rt.samples == 4                         # Karn: resends are never samples

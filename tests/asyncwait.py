"""Waiting on MAVSDK's async telemetry in the tests."""
import asyncio


async def wait_until(probe, what: str, timeout: float, period: float = 0.05):
    """Poll the async probe until it returns a truthy value; that value is returned."""
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout
    last = None
    while loop.time() < deadline:
        try:
            last = await probe()
        except Exception as e:   # telemetry not there yet
            last = e
        else:
            if last:
                return last
        await asyncio.sleep(period)
    raise AssertionError(f"timed out waiting for {what} (last: {last!r})")

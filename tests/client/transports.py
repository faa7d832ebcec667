"""httpx transports for the client's failure paths: the only thing these tests fake.

Each wraps a real ``httpx.HTTPTransport`` (or its async twin) to a real ``gmmbo serve``
and records every request it is handed, so a test can count attempts:

* ``DropResponse``: forwards a matching request (the service acts on it and commits), then
  throws the response away and raises a transport error instead (``httpx.ReadError`` by
  default), as when a connection drops on the way back. The first ``times`` matches only.
* ``FakeStatus``: answers the first ``times`` matching requests itself with an error status
  and an ``ErrorBody`` (e.g. 503 with ``Retry-After: 0``) without forwarding them.
* ``NotSent``: fails the first ``times`` matching requests with ``httpx.ConnectError``
  (not a refusal) without forwarding them, as when a connection cannot be opened: the
  service never saw them.
"""

from __future__ import annotations

from collections.abc import Callable

import httpx

Match = Callable[[httpx.Request], bool]


def on(method: str, path_suffix: str) -> Match:
    """Match requests by method and the end of their path."""

    def match(request: httpx.Request) -> bool:
        return request.method == method and request.url.path.endswith(path_suffix)

    return match


def anything(request: httpx.Request) -> bool:
    return True


class _Recording:
    def __init__(self, match: Match, times: int) -> None:
        self.match = match
        self.times = times
        self.requests: list[httpx.Request] = []
        self.faked = 0

    def count(self, method: str, path_suffix: str) -> int:
        """How many requests of this kind were handed to the transport (attempts)."""
        return sum(on(method, path_suffix)(r) for r in self.requests)

    def _should_fake(self, request: httpx.Request) -> bool:
        self.requests.append(request)
        if self.faked < self.times and self.match(request):
            self.faked += 1
            return True
        return False


class DropResponse(_Recording, httpx.BaseTransport):
    def __init__(
        self,
        match: Match = anything,
        *,
        times: int = 1,
        error: type[httpx.TransportError] = httpx.ReadError,
    ) -> None:
        super().__init__(match, times)
        self.error = error
        self.inner = httpx.HTTPTransport()

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        drop = self._should_fake(request)
        response = self.inner.handle_request(request)
        if not drop:
            return response
        response.read()  # the service has answered: whatever it did is committed
        response.close()
        raise self.error("the connection dropped before the response arrived", request=request)

    def close(self) -> None:
        self.inner.close()


class AsyncDropResponse(_Recording, httpx.AsyncBaseTransport):
    def __init__(
        self,
        match: Match = anything,
        *,
        times: int = 1,
        error: type[httpx.TransportError] = httpx.ReadError,
    ) -> None:
        super().__init__(match, times)
        self.error = error
        self.inner = httpx.AsyncHTTPTransport()

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        drop = self._should_fake(request)
        response = await self.inner.handle_async_request(request)
        if not drop:
            return response
        await response.aread()
        await response.aclose()
        raise self.error("the connection dropped before the response arrived", request=request)

    async def aclose(self) -> None:
        await self.inner.aclose()


def _fake_response(status: int, code: str, headers: dict[str, str]) -> httpx.Response:
    body = {"error": code, "detail": f"faked {status} by the test transport", "field": None}
    return httpx.Response(status, json=body, headers=headers)


class FakeStatus(_Recording, httpx.BaseTransport):
    def __init__(
        self,
        match: Match = anything,
        *,
        times: int = 1,
        status: int = 503,
        code: str = "unavailable",
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(match, times)
        self.status, self.code = status, code
        self.headers = {"Retry-After": "0"} if headers is None else headers
        self.inner = httpx.HTTPTransport()

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        if self._should_fake(request):
            return _fake_response(self.status, self.code, self.headers)
        return self.inner.handle_request(request)

    def close(self) -> None:
        self.inner.close()


class AsyncFakeStatus(_Recording, httpx.AsyncBaseTransport):
    def __init__(
        self,
        match: Match = anything,
        *,
        times: int = 1,
        status: int = 503,
        code: str = "unavailable",
        headers: dict[str, str] | None = None,
    ) -> None:
        super().__init__(match, times)
        self.status, self.code = status, code
        self.headers = {"Retry-After": "0"} if headers is None else headers
        self.inner = httpx.AsyncHTTPTransport()

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        if self._should_fake(request):
            return _fake_response(self.status, self.code, self.headers)
        return await self.inner.handle_async_request(request)

    async def aclose(self) -> None:
        await self.inner.aclose()


class NotSent(_Recording, httpx.BaseTransport):
    def __init__(self, match: Match = anything, *, times: int = 1) -> None:
        super().__init__(match, times)
        self.inner = httpx.HTTPTransport()

    def handle_request(self, request: httpx.Request) -> httpx.Response:
        if self._should_fake(request):
            raise httpx.ConnectError("the connection could not be opened", request=request)
        return self.inner.handle_request(request)

    def close(self) -> None:
        self.inner.close()


class AsyncNotSent(_Recording, httpx.AsyncBaseTransport):
    def __init__(self, match: Match = anything, *, times: int = 1) -> None:
        super().__init__(match, times)
        self.inner = httpx.AsyncHTTPTransport()

    async def handle_async_request(self, request: httpx.Request) -> httpx.Response:
        if self._should_fake(request):
            raise httpx.ConnectError("the connection could not be opened", request=request)
        return await self.inner.handle_async_request(request)

    async def aclose(self) -> None:
        await self.inner.aclose()


class Counting(DropResponse):
    """A pass-through transport that only counts (drops nothing)."""

    def __init__(self) -> None:
        super().__init__(anything, times=0)

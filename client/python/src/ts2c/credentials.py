"""What a client presents to a ts2c server configured with ``[security]``:
TLS roots (and a client certificate, for mutual TLS) and the bearer token that
every ``ts2c.v1`` call must carry."""

from __future__ import annotations

import os
from dataclasses import dataclass

import grpc


@dataclass(frozen=True)
class Credentials:
    """TLS material (PEM bytes) and a bearer token; all optional.

    With any TLS field the channel is TLS (``root_certificates`` None: the
    system's roots); the token travels as ``authorization: Bearer <token>``.
    """

    token: str | None = None
    root_certificates: bytes | None = None
    certificate_chain: bytes | None = None
    private_key: bytes | None = None
    #: The name the server's certificate carries, when not the URL's host.
    server_name: str | None = None

    def __repr__(self) -> str:  # never show the token
        return (
            f"Credentials(token={'<set>' if self.token else None}, "
            f"tls={self.tls}, client_certificate={self.certificate_chain is not None})"
        )

    @property
    def tls(self) -> bool:
        return any(v is not None for v in (self.root_certificates, self.certificate_chain, self.private_key))

    @classmethod
    def from_files(
        cls,
        token_file: str | None = None,
        token_env: str | None = None,
        ca_cert: str | None = None,
        client_cert: str | None = None,
        client_key: str | None = None,
        server_name: str | None = None,
    ) -> "Credentials":
        """Reads the token from a file or an environment variable (never from
        the command line) and the PEM files."""
        if token_file and token_env:
            raise ValueError("give a token file or a token variable, not both")
        token = None
        if token_file:
            with open(token_file, encoding="utf-8") as f:
                token = f.read().strip()
        elif token_env:
            token = os.environ.get(token_env)
            if token is None:
                raise ValueError(f"the token variable {token_env} is not set")
            token = token.strip()
        if token == "":
            raise ValueError("the token is empty")

        def read(path: str | None) -> bytes | None:
            if path is None:
                return None
            with open(path, "rb") as f:
                return f.read()

        return cls(token, read(ca_cert), read(client_cert), read(client_key), server_name)

    def channel(self, target: str, tls: bool = False) -> grpc.Channel:
        """A channel to ``target`` (``host:port``) presenting these credentials
        (TLS with the system's roots when ``tls`` and no TLS field is set)."""
        options = []
        if self.server_name:
            options.append(("grpc.ssl_target_name_override", self.server_name))
        if self.tls or tls:
            creds = grpc.ssl_channel_credentials(self.root_certificates, self.private_key, self.certificate_chain)
            channel = grpc.secure_channel(target, creds, options=options)
        else:
            channel = grpc.insecure_channel(target, options=options)
        if self.token:
            channel = grpc.intercept_channel(channel, _BearerToken(self.token))
        return channel


class _BearerToken(
    grpc.UnaryUnaryClientInterceptor,
    grpc.UnaryStreamClientInterceptor,
    grpc.StreamUnaryClientInterceptor,
    grpc.StreamStreamClientInterceptor,
):
    """Adds the token to every call's metadata (TLS or not: the server decides
    whether plain text is acceptable; on loopback it is)."""

    def __init__(self, token: str):
        self._header = ("authorization", f"Bearer {token}")

    def _details(self, details):
        metadata = list(details.metadata or []) + [self._header]
        return _CallDetails(
            details.method, details.timeout, metadata, details.credentials, details.wait_for_ready, details.compression
        )

    def intercept_unary_unary(self, continuation, details, request):
        return continuation(self._details(details), request)

    def intercept_unary_stream(self, continuation, details, request):
        return continuation(self._details(details), request)

    def intercept_stream_unary(self, continuation, details, requests):
        return continuation(self._details(details), requests)

    def intercept_stream_stream(self, continuation, details, requests):
        return continuation(self._details(details), requests)


@dataclass(frozen=True)
class _CallDetails(grpc.ClientCallDetails):
    method: str
    timeout: float | None
    metadata: list
    credentials: object
    wait_for_ready: bool | None
    compression: object


def target(url: str) -> str:
    """``host:port`` of a URL (``http://``, ``https://``, ``grpc://`` or none)."""
    for prefix in ("http://", "https://", "grpc://"):
        if url.startswith(prefix):
            return url[len(prefix) :]
    return url


def make_channel(url: str, credentials: Credentials | None) -> grpc.Channel:
    """The channel every client object opens: plain, or with ``credentials``
    (an ``https://`` URL is TLS)."""
    return (credentials or Credentials()).channel(target(url), tls=url.startswith("https://"))

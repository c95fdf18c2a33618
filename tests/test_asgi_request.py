"""The service reads a request's URL parameters on its own fast path (server.app.ServiceRequest,
for Flask and server.asgi): they must be exactly what werkzeug reads, for any query string a
client can send; one that is not UTF-8 is the caller's error, not a 500."""

from __future__ import annotations

import urllib.parse

from hypothesis import example, given, settings
from hypothesis import strategies as st
from werkzeug.wrappers import Request

from kb.errors import BadInput
from server.app import ServiceRequest


def _environ(query_string: bytes) -> dict:
    # As server.asgi builds it: the raw bytes, one character per byte.
    return {"REQUEST_METHOD": "GET", "QUERY_STRING": query_string.decode("latin-1"),
            "SERVER_NAME": "localhost", "SERVER_PORT": "80", "wsgi.url_scheme": "http"}


def _both(query_string: bytes) -> tuple[object, object]:
    """Each request class's parameters, or "not UTF-8" where it refused the string
    (werkzeug raises UnicodeDecodeError, the service's request ``bad_encoding``)."""
    def read(request_class):
        try:
            return list(request_class(_environ(query_string)).args.items(multi=True))
        except UnicodeDecodeError:
            return "not UTF-8"
        except BadInput as error:
            assert error.code == "bad_encoding"
            return "not UTF-8"
    return read(ServiceRequest), read(Request)


_FIELD_TEXT = st.text(alphabet=st.characters(codec="utf-8", exclude_categories=["Cs"]), max_size=40)
_RAW_ALPHABET = b"abcXYZ019%+&=\\;#/ \x00\x7f\x80\xc3\xa9\xff"


@settings(max_examples=400, deadline=None)
@given(st.lists(st.tuples(_FIELD_TEXT, _FIELD_TEXT), max_size=5),
       st.sampled_from([urllib.parse.quote, urllib.parse.quote_plus,
                        lambda text: urllib.parse.quote(text, safe="%\\+=&")]))
def test_parameters_a_client_encoded_are_read_as_werkzeug_reads_them(fields, encode):
    query_string = "&".join(f"{encode(name)}={encode(value)}" for name, value in fields).encode("ascii")
    ours, theirs = _both(query_string)
    assert ours == theirs


@settings(max_examples=400, deadline=None)
@given(st.lists(st.sampled_from([bytes([byte]) for byte in _RAW_ALPHABET]
                                + [b"%41", b"%e2%82%ac", b"%C3", b"%zz", b"%4", b"%", b"\\x41"]),
                max_size=30).map(b"".join))
@example(b"query=%41%")                 # an escape, then a % that escapes nothing
@example(b"a=%C3%A9&b=%C3")             # UTF-8, then half a character
@example(b"q=\\x41%5Cx41")              # backslashes next to escapes
@example(b"&&=&a&=b&a=1&a=2")           # empty fields, blank names and values, repeats
@example("q=é".encode())          # a raw byte that is not ASCII
def test_any_query_string_is_read_as_werkzeug_reads_it(query_string):
    ours, theirs = _both(query_string)
    assert ours == theirs


def test_a_query_text_is_decoded_on_the_fast_path():
    text = 'SELECT * WHERE { ?s <http://ex.org/p#a+b> "x&y=z%" } # \\u0041 é'
    request = ServiceRequest(_environ(b"query=" + urllib.parse.quote(text).encode("ascii")))
    assert request.args.getlist("query") == [text]

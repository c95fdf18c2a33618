"""SERVICE is refused wherever the grammar lets it hide; the rest of a query's text is not
syntax; uids are matched whole.

The generator writes queries Oxigraph itself parses (each example is checked by
Oxigraph's parser first, so a wrong generator fails the test instead of passing it) with
a SERVICE pattern in some nested position, its keyword in any case, its endpoint an IRI, a
prefixed name or a variable (escapes in both), and around it IRIs, strings and comments
that hold ``#``, quotes, braces and the word SERVICE itself. Every such query must be
refused. The keyword is sometimes spelled with code point escapes too: Oxigraph does not
read those as the keyword (a syntax error), rdflib does; refused all the same.
"""

from __future__ import annotations

import pyoxigraph as ox
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from kb.errors import BadInput
from kb.identifiers import check_uid
from kb.sparql.checks import check_public_query

REFUSALS = ("service_refused", "sparql_syntax")


def _escape(character: str, form: int) -> str:
    if form == 1:
        return f"\\u{ord(character):04X}"
    if form == 2:
        return f"\\U{ord(character):08x}"
    return character


@st.composite
def keyword(draw, word: str = "SERVICE") -> str:
    """``word`` in random case, some of its letters as ``\\uXXXX`` / ``\\UXXXXXXXX``."""
    letters = []
    for letter in word:
        letter = letter.lower() if draw(st.booleans()) else letter
        letters.append(_escape(letter, draw(st.sampled_from([0, 0, 1, 2]))))
    return "".join(letters)


@st.composite
def endpoint(draw) -> str:
    kind = draw(st.sampled_from(["iri", "escaped_iri", "prefixed", "escaped_prefixed", "variable"]))
    if kind == "iri":
        return "<http://127.0.0.1:9/probe>"
    if kind == "escaped_iri":
        return "<http://127.0.0.1:9/\\u0070robe#>"
    if kind == "prefixed":
        return "ep:probe"
    if kind == "escaped_prefixed":
        return "ep:\\u0070robe"
    return "?endpoint"


#: Text that sits between patterns: IRIs holding '#', escapes and the keyword, strings
#: holding quotes, braces and '#', comments holding the keyword and a quote.
FILLERS = [
    " ",
    "\n\t",
    "# SERVICE <http://x/> { ?a ?b ?c } '\n",
    " ?s ?p <http://x/\\u0041#> . ",
    " ?s ?p <http://x/SERVICE#FROM> . ",
    " ?s ?p \"SERVICE { } # '\" . ",
    " ?s ?p 'a \\' # SERVICE' . ",
    " ?s ?p '''multi\nline SERVICE # \"\"\" ''' . ",
    ' ?s ?p """x " y # z""" . ',
    " ?s ep:a\\'b ?o . ",
    " ?s ep:x\\#y ?o . ",
    " OPTIONAL { ?s ?p <http://x/\\u0041#> } ",
]


@st.composite
def hidden_service(draw) -> tuple[str, bool]:
    """A query and whether its SERVICE keyword or endpoint name is spelled with escapes."""
    silent = draw(st.sampled_from(["", " SILENT", " silent"]))
    service = draw(keyword())
    target = draw(endpoint())
    pattern = (f"{service}{silent} {target} "
               f"{{ ?a ?b ?c . {draw(st.sampled_from(FILLERS))} }}")
    for _ in range(draw(st.integers(0, 3))):
        wrapper = draw(st.sampled_from([
            "{{ {} }}",
            "OPTIONAL {{ {} }}",
            "?s ?p ?o FILTER {ex}EXISTS {{ {} }}",
            "?s ?p ?o FILTER NOT {ex}EXISTS {{ {} }}",
            "MINUS {{ {} }}",
            "{{ SELECT * WHERE {{ {} }} }}",
            "GRAPH ?g {{ {} }}",
            "{{ {} }} UNION {{ ?x ?y ?z }}",
            "?s ?p ?o BIND({ex}EXISTS {{ {} }} AS ?e)",
        ]))
        pattern = wrapper.format(pattern, ex="")
    before = draw(st.sampled_from(FILLERS))
    after = draw(st.sampled_from(FILLERS))
    form = draw(st.sampled_from(["SELECT * WHERE", "select * ", "ASK", "CONSTRUCT { ?s ?p ?o } WHERE",
                                 "SELECT (COUNT(*) AS ?n) WHERE", "DESCRIBE ?s WHERE"]))
    prologue = draw(st.sampled_from([
        "", "# a comment\n", "BASE <http://b/>\n", "# SERVICE in a comment\r",
        "PREFIX re: <http://www.roboearth.org/kb/mapservice#>\n", "prefix : <http://x/service#> ",
        "PREFIX e: <http://x/\\u0041#>\n"]))
    text = f"{prologue}PREFIX ep: <http://127.0.0.1:9/>\n{form} {{ {before} {pattern} {after} }}"
    # Oxigraph reads no \u escape in a keyword or a prefixed name (the SPARQL grammar's
    # code point escapes apply to the whole text; rdflib applies them, so both are refused).
    return text, "\\" in service or "\\" in target


@settings(max_examples=400, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(hidden_service())
def test_service_is_refused_wherever_it_hides(example):
    text, keyword_escaped = example
    _assert_oxigraph_reads_a_service_call(text, may_fail_to_parse=keyword_escaped)
    with pytest.raises(BadInput) as refused:
        check_public_query(text)
    assert refused.value.code in REFUSALS, (text, refused.value.message)


def _assert_oxigraph_reads_a_service_call(text: str, *, may_fail_to_parse: bool) -> None:
    """The text is a query Oxigraph parses: its evaluation over an empty store either ends
    or fails calling the endpoint (port 9, discard, nothing listens), never with a syntax
    error (unless the keyword is escaped)."""
    try:
        result = ox.Store().query(text)
        if not isinstance(result, ox.QueryBoolean):
            list(result)
    except SyntaxError as error:
        if may_fail_to_parse:
            return
        raise AssertionError(f"the generator wrote a query Oxigraph does not parse: {text!r}: {error}")
    except OSError:
        pass  # it tried the endpoint


@pytest.mark.parametrize("text", [
    # The attack of the issue: the escape made the old text scanner read '#>' as a comment.
    r"SELECT * WHERE { OPTIONAL { ?s ?p <http://x/\u0041#> } SERVICE <http://127.0.0.1:9/probe> { ?a ?b ?c } }",
    r"SELECT * WHERE { \u0053ERVICE <http://127.0.0.1:9/> { ?a ?b ?c } }",
    r"SELECT * WHERE { \u005Cu0053ERVICE <http://127.0.0.1:9/> { ?a ?b ?c } }",
    "SELECT * { ?s ?p ?o FILTER EXISTS { SeRvIcE SILENT <http://127.0.0.1:9/> { ?a ?b ?c } } }",
    "SELECT * { { SELECT * { SERVICE ?endpoint { ?a ?b ?c } } } }",
    # '<1)SERVICE#c>' looks like an IRI to a scanner: FILTER's '<', then a comment.
    "SELECT * { ?a ?b ?c FILTER(?a<1)SERVICE#c>\n<http://127.0.0.1:9/>{ ?x ?y ?z } }",
    # After the skipped prologue, the keyword.
    "PREFIX re: <http://www.roboearth.org/kb/mapservice#>\nSELECT * { SERVICE <http://127.0.0.1:9/> { ?a ?b ?c } }",
])
def test_the_known_disguises_are_refused(text):
    with pytest.raises(BadInput) as refused:
        check_public_query(text)
    assert refused.value.code in REFUSALS


@pytest.mark.parametrize("text, dataset", [
    ('SELECT * WHERE { ?s <http://x/SERVICE#FROM> "SERVICE FROM" } # SERVICE FROM', False),
    ("SELECT * WHERE { ?s ?p '''a\nSERVICE\nb''' }", False),
    ("SELECT ?service WHERE { ?service ?p ?o }", False),
    ("SELECT * FROM <http://g/1> WHERE { ?s ?p ?o }", True),
    ("ASK from named <http://g/1> { GRAPH ?g { ?s ?p ?o } }", True),
    (r"ASK \u0046ROM <http://g/1> { ?s ?p ?o }", True),
    ("SELECT * WHERE { ?s ?p ?o }", False),
    ("PREFIX re: <http://www.roboearth.org/kb/mapservice#>\nSELECT ?m { ?m re:mapKind ?k }", False),
])
def test_keywords_in_iris_strings_and_comments_are_not_syntax(text, dataset):
    assert check_public_query(text).states_its_dataset is dataset


@pytest.mark.parametrize("text", [
    "INSERT DATA { <http://e/s> <http://e/p> 1 }",
    "PREFIX e: <http://e/>\n# SERVICE in a comment\nDELETE WHERE { ?s ?p ?o }",
    "DROP ALL",
    "LOAD <http://127.0.0.1:9/data.ttl>",
])
def test_an_update_is_refused_as_one(knowledge_base, text):
    from kb.sparql.results import negotiate

    with pytest.raises(BadInput) as refused:
        knowledge_base.store.answer(text, formats=negotiate(None), row_limit=10, time_limit=5.0)
    assert refused.value.code == "update_refused"


@pytest.mark.parametrize("uid", ["abc\n", "abc\r\n", "a b", "", "-a", "a" * 129, "ab/c"])
def test_a_uid_is_matched_whole(uid):
    with pytest.raises(BadInput) as refused:
        check_uid(uid)
    assert refused.value.code == "bad_uid"


def test_an_iri_with_a_newline_after_the_uid_is_not_ours(knowledge_base):
    base = knowledge_base.settings.base_iri
    assert knowledge_base.uid_of(f"{base}robots/pr2", "robots") == "pr2"
    assert knowledge_base.uid_of(f"{base}robots/pr2\n", "robots") is None

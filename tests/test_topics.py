import re

import pytest

from rfidnav.schemas import messages
from rfidnav.schemas.topics import JSON_ENCODING, TOPICS, TOPICS_BY_NAME, markdown_table, match_key, topic
from tests.conftest import REPO


def test_names_and_templates_are_unique():
    assert len(TOPICS_BY_NAME) == len(TOPICS)
    assert len({t.key_template for t in TOPICS}) == len(TOPICS)


def test_keys_are_versioned_hierarchical_snake_case():
    for t in TOPICS:
        chunks = t.key_template.split("/")
        assert chunks[:3] == ["rfidnav", "v1", "{site}"], t.name
        for chunk in chunks:
            assert re.fullmatch(r"[a-z0-9_]+|\{[a-z]+\}", chunk), (t.name, chunk)


def test_every_topic_carries_a_named_schema_with_json_encoding():
    for t in TOPICS:
        assert t.encoding.startswith(JSON_ENCODING + ";")
        assert t.model.schema_id() in t.encoding
        assert t.rate_hz > 0


def test_every_message_model_is_on_the_bus():
    carried = {t.model for t in TOPICS}
    assert set(messages.ALL_MODELS) == carried


def test_key_round_trips_through_the_table():
    for t in TOPICS:
        fields = {f: f"x{i}" for i, f in enumerate(t.fields)}
        key = t.key(**fields)
        entry, parsed = match_key(key)
        assert entry is t and parsed == fields


def test_selector_leaves_missing_fields_as_wildcards():
    assert topic("track").selector(site="demo") == "rfidnav/v1/demo/rsu/*/track/*"
    assert topic("track").selector(site="demo", rsu="rsu2") == "rfidnav/v1/demo/rsu/rsu2/track/*"
    assert topic("rsu_tag_read").selector(site="demo", rsu="rsu1") == "rfidnav/v1/demo/rsu/rsu1/antenna/*/tag_read"


@pytest.mark.parametrize("bad", ["a/b", "*", "", "x y", "@admin"])
def test_key_fields_must_be_plain_chunks(bad):
    with pytest.raises(ValueError):
        topic("track").key(site="demo", rsu="rsu1", epc=bad)


def test_readme_topic_table_is_the_generated_one():
    readme = (REPO / "README.md").read_text()
    assert markdown_table() in readme, "README topic table is stale: paste `rfidnav topics` output"

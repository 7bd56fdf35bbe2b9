#!/usr/bin/env python3
"""Validates allphotons' Bluesky documents against event-model's JSON schemas.

    python scripts/check_documents.py RUN_OR_SCAN_FOLDER/documents.jsonl [...]

Each line of documents.jsonl is `[name, doc]` (suitcase-jsonl's form). Every document is
validated with `event_model.schema_validators[DocumentNames.<name>]`, and the sequence is
checked per run (a scan folder that was resumed holds one run per call): start first and
stop last, each descriptor before its events and linked to the start, seq_num 1, 2, ... per
stream, each stream_datum after its stream_resource and its descriptor, and the stop's
num_events equal to the events of each stream. Prints `ok FILE: N runs, M documents` and
exits non-zero naming the first problem.
"""
import json
import sys

from event_model import DocumentNames, schema_validators


def runs(path):
    current = None
    with open(path, encoding="utf-8") as f:
        for number, line in enumerate(f, 1):
            name, doc = json.loads(line)
            if name == "start":
                if current is not None:
                    yield current
                current = []
            if current is None:
                raise AssertionError(f"{path}:{number}: {name} before any start")
            current.append((number, name, doc))
    if current is not None:
        yield current


def check_run(path, docs):
    where = lambda n: f"{path}:{n}"
    first, last = docs[0], docs[-1]
    assert first[1] == "start", f"{where(first[0])}: the run does not begin with start"
    assert last[1] == "stop", f"{where(last[0])}: the run does not end with stop"
    start_uid = first[2]["uid"]
    descriptors, counts, resources, uids = {}, {}, set(), set()
    for number, name, doc in docs:
        schema_validators[getattr(DocumentNames, name)].validate(doc)
        uid = doc["uid"]
        assert uid not in uids, f"{where(number)}: uid {uid} repeated"
        uids.add(uid)
        if name == "descriptor":
            assert doc["run_start"] == start_uid, f"{where(number)}: descriptor of another run"
            descriptors[uid] = doc["name"]
            counts[doc["name"]] = 0
        elif name == "event":
            stream = descriptors.get(doc["descriptor"])
            assert stream is not None, f"{where(number)}: event before its descriptor"
            counts[stream] += 1
            assert doc["seq_num"] == counts[stream], f"{where(number)}: seq_num {doc['seq_num']}, expected {counts[stream]}"
        elif name == "stream_resource":
            assert doc["run_start"] == start_uid, f"{where(number)}: resource of another run"
            resources.add(uid)
        elif name == "stream_datum":
            assert doc["stream_resource"] in resources, f"{where(number)}: datum before its stream_resource"
            assert doc["descriptor"] in descriptors, f"{where(number)}: datum before its descriptor"
        elif name == "stop":
            assert number == last[0], f"{where(number)}: stop before the end of the run"
            assert doc["run_start"] == start_uid, f"{where(number)}: stop of another run"
            assert doc["num_events"] == counts, f"{where(number)}: num_events {doc['num_events']}, counted {counts}"
        elif name == "start":
            assert number == first[0], f"{where(number)}: a second start"
    return len(docs)


def main(paths):
    if not paths:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    for path in paths:
        found = list(runs(path))
        assert found, f"{path}: no documents"
        total = sum(check_run(path, r) for r in found)
        print(f"ok {path}: {len(found)} runs, {total} documents")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except Exception as e:  # noqa: BLE001 - the message is the report
        print(f"FAILED: {type(e).__name__}: {e}", file=sys.stderr)
        sys.exit(1)

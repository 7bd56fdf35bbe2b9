#!/usr/bin/env python3
"""Validates allphotons' Bluesky documents against event-model's JSON schemas.

    python scripts/check_documents.py RUN_OR_SCAN_FOLDER/documents.jsonl [...]

Each line of documents.jsonl is `[name, doc]` (suitcase-jsonl's form). Every document is
validated with `event_model.schema_validators[DocumentNames.<name>]`, and the sequence is
checked per run (a scan folder that was resumed holds one run per call): start first and
stop last, each descriptor before its events and linked to the start, seq_num 1, 2, ... per
stream, each stream_datum after its stream_resource and its descriptor, and the stop's
num_events equal to the events of each stream. Every stream_resource of mimetype
application/x-hdf5 is opened with h5py (its uri relative to the documents' folder, its
parameters' dataset) and every stream_datum on it is read: its rows must exist, have the shape
the descriptor's data key gives, and sum to the `photons` of the event it completes (a run's
increment: the event's `first_frame` must equal the file's `first_frame` there; a scan point:
the resource's point and repeat must be the event's, and the row must equal the point's `.npy`
copy that the resource's `parameters.npy` names, dtype, shape and every byte). Prints `ok FILE: N runs, M
documents, K datums read` and exits non-zero naming the first problem.
"""
import json
import os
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
    keys, hdf5, datums, read = {}, {}, {}, 0
    for number, name, doc in docs:
        schema_validators[getattr(DocumentNames, name)].validate(doc)
        uid = doc["uid"]
        assert uid not in uids, f"{where(number)}: uid {uid} repeated"
        uids.add(uid)
        if name == "descriptor":
            assert doc["run_start"] == start_uid, f"{where(number)}: descriptor of another run"
            descriptors[uid] = doc["name"]
            counts[doc["name"]] = 0
            keys[uid] = doc["data_keys"]
        elif name == "event":
            stream = descriptors.get(doc["descriptor"])
            assert stream is not None, f"{where(number)}: event before its descriptor"
            counts[stream] += 1
            assert doc["seq_num"] == counts[stream], f"{where(number)}: seq_num {doc['seq_num']}, expected {counts[stream]}"
            datum = datums.pop((doc["descriptor"], doc["seq_num"]), None)
            if datum is not None:
                read += check_datum(path, number, datum, doc)
        elif name == "stream_resource":
            assert doc["run_start"] == start_uid, f"{where(number)}: resource of another run"
            resources.add(uid)
            if doc["mimetype"] == "application/x-hdf5":
                hdf5[uid] = doc
        elif name == "stream_datum":
            assert doc["stream_resource"] in resources, f"{where(number)}: datum before its stream_resource"
            assert doc["descriptor"] in descriptors, f"{where(number)}: datum before its descriptor"
            resource = hdf5.get(doc["stream_resource"])
            if resource is not None:
                key = keys[doc["descriptor"]][resource["data_key"]]
                for seq in range(doc["seq_nums"]["start"], doc["seq_nums"]["stop"]):
                    datums[(doc["descriptor"], seq)] = (number, doc, resource, key)
        elif name == "stop":
            assert number == last[0], f"{where(number)}: stop before the end of the run"
            assert doc["run_start"] == start_uid, f"{where(number)}: stop of another run"
            assert doc["num_events"] == counts, f"{where(number)}: num_events {doc['num_events']}, counted {counts}"
        elif name == "start":
            assert number == first[0], f"{where(number)}: a second start"
    assert not datums, f"{path}: datums with no event: {sorted(datums)}"
    return len(docs), read


def check_datum(path, number, datum, event):
    """The datum's rows of its HDF5 resource against the event it completes."""
    import h5py

    datum_line, doc, resource, key = datum
    where = f"{path}:{datum_line}"
    file = os.path.join(os.path.dirname(os.path.abspath(path)), resource["uri"])
    with h5py.File(file, "r") as f:
        data = f[resource["parameters"]["dataset"]]
        start, stop = doc["indices"]["start"], doc["indices"]["stop"]
        assert 0 <= start < stop <= data.shape[0], f"{where}: rows {start}..{stop} of {file} ({data.shape[0]} rows)"
        assert stop - start == doc["seq_nums"]["stop"] - doc["seq_nums"]["start"], f"{where}: rows and events differ in number"
        row = event["seq_num"] - doc["seq_nums"]["start"] + start
        block = data[row]
        assert list(block.shape) == key["shape"], f"{where}: row shape {block.shape}, the descriptor says {key['shape']}"
        total = int(block.sum(dtype="float64" if block.dtype.kind == "f" else "uint64"))
        assert total == event["data"]["photons"], f"{where}: row {row} of {file} sums to {total}, its event (line {number}) has {event['data']['photons']} photons"
        if "first_frame" in event["data"]:
            first = int(f["increments/first_frame"][row])
            assert first == event["data"]["first_frame"], f"{where}: first_frame {first} in {file}, {event['data']['first_frame']} in the event"
        npy = resource["parameters"].get("npy")
        if npy is not None:
            # A scan point: the resource names its point and its .npy copy, which must be the
            # same image bit for bit.
            import numpy

            for k in ("point", "repeat"):
                assert resource["parameters"][k] == event["data"][k], f"{where}: the resource is {k} {resource['parameters'][k]}, its event (line {number}) {event['data'][k]}"
            copy = numpy.load(os.path.join(os.path.dirname(os.path.abspath(path)), npy))
            assert copy.dtype == block.dtype and copy.shape == block.shape, f"{where}: {npy} is {copy.dtype} {copy.shape}, row {row} of {file} {block.dtype} {block.shape}"
            assert copy.tobytes() == block.tobytes(), f"{where}: row {row} of {file} differs from {npy}"
    return 1


def main(paths):
    if not paths:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    for path in paths:
        found = list(runs(path))
        assert found, f"{path}: no documents"
        checked = [check_run(path, r) for r in found]
        total = sum(n for n, _ in checked)
        read = sum(r for _, r in checked)
        print(f"ok {path}: {len(found)} runs, {total} documents, {read} datums read")
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main(sys.argv[1:]))
    except Exception as e:  # noqa: BLE001 - the message is the report
        print(f"FAILED: {type(e).__name__}: {e}", file=sys.stderr)
        sys.exit(1)

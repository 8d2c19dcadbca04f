// A client that is not Python: decodes an aec_dist.v1.Status message (protobuf wire
// format, read from stdin) with no library, and prints its staleness buckets as JSON.
// Repeated messages of two int64s come out as plain numbers; the deprecated
// map<int64, int64> is what JSON-minded clients (e.g. @grpc/proto-loader with longs as
// strings) mangled.
"use strict";
const input = require("fs").readFileSync(0);

function varint(bytes, i) {
  let value = 0n, shift = 0n;
  for (;;) {
    const byte = bytes[i++];
    value |= BigInt(byte & 0x7f) << shift;
    if (!(byte & 0x80)) return [value, i];
    shift += 7n;
  }
}

function* fields(bytes) {
  let i = 0;
  while (i < bytes.length) {
    let key;
    [key, i] = varint(bytes, i);
    const number = Number(key >> 3n), wire = Number(key & 7n);
    if (wire === 0) {
      let value;
      [value, i] = varint(bytes, i);
      yield [number, value];
    } else if (wire === 2) {
      let length;
      [length, i] = varint(bytes, i);
      yield [number, bytes.subarray(i, i + Number(length))];
      i += Number(length);
    } else if (wire === 1 || wire === 5) {
      i += wire === 1 ? 8 : 4;  // fixed64 / fixed32 (doubles, floats): not needed here
    } else {
      throw new Error(`unexpected wire type ${wire}`);
    }
  }
}

const STALENESS = 13, BUCKETS = 5;  // Status.staleness, Staleness.buckets
const buckets = [];
for (const [number, staleness] of fields(input)) {
  if (number !== STALENESS) continue;
  for (const [field, bucket] of fields(staleness)) {
    if (field !== BUCKETS) continue;
    const entry = {staleness: 0, count: 0};
    for (const [k, v] of fields(bucket)) {
      if (k === 1) entry.staleness = Number(v);
      if (k === 2) entry.count = Number(v);
    }
    buckets.push(entry);
  }
}
console.log(JSON.stringify(buckets));

// Reads a graspbag output MCAP with the libraries Foxglove's viewer is built on (@mcap/core for the
// container, @mcap/support for chunk decompression, protobufjs for the protobuf schemas stored in the
// file) and checks that every annotation's timestamp equals, to the nanosecond, the stamp of an image
// on its source topic: that is how Foxglove's Image panel pairs an ImageAnnotations message with an image.
//
//   node check.mjs OUT.mcap      -> prints one JSON line; exit 0 when every annotation is paired
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";

const path = process.argv[2];
const handle = await open(path, "r");
const readable = {
  size: async () => BigInt((await handle.stat()).size),
  read: async (offset, length) => {
    const buf = new Uint8Array(Number(length));
    await handle.read(buf, 0, Number(length), Number(offset));
    return buf;
  },
};
const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers: await loadDecompressHandlers() });

const roots = new Map();
function protobufType(schema) {
  if (!roots.has(schema.id)) {
    const set = descriptor.FileDescriptorSet.decode(schema.data);
    roots.set(schema.id, protobuf.Root.fromDescriptor(set).lookupType(schema.name));
  }
  return roots.get(schema.id);
}

const ns = (sec, nsec) => BigInt(sec) * 1000000000n + BigInt(nsec);
const tsOf = (t) => (t ? ns(t.seconds ?? t.sec ?? 0, t.nanos ?? t.nsec ?? 0) : 0n);

// The image stamp as graspbag defines it: the header stamp, or the log time when the stamp is zero.
function imageStamp(channel, schema, message) {
  const data = message.data;
  const view = new DataView(data.buffer, data.byteOffset, data.byteLength);
  let stamp;
  if (channel.messageEncoding === "protobuf") {
    stamp = tsOf(protobufType(schema).toObject(protobufType(schema).decode(data), { longs: String }).timestamp);
  } else if (channel.messageEncoding === "json") {
    stamp = tsOf(JSON.parse(new TextDecoder().decode(data)).timestamp);
  } else if (channel.messageEncoding === "cdr") {
    stamp = ns(view.getInt32(4, true), view.getUint32(8, true)); // after the 4-byte encapsulation header
  } else if (channel.messageEncoding === "ros1") {
    stamp = ns(view.getUint32(4, true), view.getUint32(8, true)); // after the header's seq
  } else {
    throw new Error(`unknown message encoding ${channel.messageEncoding} on ${channel.topic}`);
  }
  return stamp === 0n ? message.logTime : stamp;
}

const stamps = new Map(); // source topic -> Set of image stamps
const annotations = []; // [source topic, stamp, what]
let decoded = 0;
for await (const message of reader.readMessages()) {
  const channel = reader.channelsById.get(message.channelId);
  const schema = reader.schemasById.get(channel.schemaId);
  decoded += 1;
  const m = channel.topic.match(/^\/graspbag(\/.*)\/annotations$/);
  if (m) {
    const type = protobufType(schema);
    const msg = type.toObject(type.decode(message.data), { longs: String, defaults: true });
    for (const p of msg.points ?? []) annotations.push([m[1], tsOf(p.timestamp), "points"]);
    for (const t of msg.texts ?? []) annotations.push([m[1], tsOf(t.timestamp), "text"]);
    for (const c of msg.circles ?? []) annotations.push([m[1], tsOf(c.timestamp), "circle"]);
  } else if (channel.topic.endsWith("/heatmap") || channel.topic.startsWith("/graspbag/")) {
    if (channel.messageEncoding === "protobuf") protobufType(schema).decode(message.data);
    else JSON.parse(new TextDecoder().decode(message.data));
  } else if (channel.topic.startsWith("/graspbag")) {
    JSON.parse(new TextDecoder().decode(message.data)); // hypotheses
  } else {
    if (!stamps.has(channel.topic)) stamps.set(channel.topic, new Set());
    stamps.get(channel.topic).add(imageStamp(channel, schema, message));
  }
}
const unpaired = annotations.filter(([topic, stamp]) => !stamps.get(topic)?.has(stamp));
const result = {
  messages: decoded,
  image_topics: [...stamps.keys()],
  annotations: annotations.length,
  unpaired: unpaired.length,
  first_unpaired: unpaired.slice(0, 3).map(([t, s, w]) => `${t} ${w} @ ${s}`),
};
console.log(JSON.stringify(result));
await handle.close();
process.exit(unpaired.length === 0 && annotations.length > 0 ? 0 : 1);

// Reads an MCAP the way Foxglove's viewer does and checks what a graspbag user would see:
// - every channel is turned into a reader by parseChannel (viewer.mjs) and every message is decoded by
//   it; a channel the viewer would refuse, or a message it cannot decode, is a failure;
// - every ImageAnnotations timestamp equals, to the nanosecond, the stamp of an image on its source
//   topic (how the Image panel pairs annotations with an image).
//
//   node check.mjs OUT.mcap [...]        -> one JSON line per file; exit 0 when all is well
//   node check.mjs --schemas A.json ...  -> runs each JSON Schema through parseJsonSchema
import { open, readFile } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";
import { parseChannel, parseJsonSchema } from "./viewer.mjs";

const ns = (sec, nsec) => BigInt(sec ?? 0) * 1000000000n + BigInt(nsec ?? 0);
const tsOf = (t) => (t ? ns(t.seconds ?? t.sec ?? t.secs, t.nanos ?? t.nsec ?? t.nanosec ?? t.nsecs) : 0n);

const IMAGE_TYPES = new Set([
  "sensor_msgs/msg/Image", "sensor_msgs/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/CompressedImage",
  "foxglove.RawImage", "foxglove.CompressedImage",
]);

async function checkSchemas(paths) {
  const failures = [];
  for (const p of paths) {
    const schema = JSON.parse(await readFile(p, "utf8"));
    try {
      parseJsonSchema(schema, schema.title ?? p);
    } catch (err) {
      failures.push(`${p}: ${err.message}`);
    }
  }
  console.log(JSON.stringify({ schemas: paths.length, failures }));
  return failures.length === 0;
}

async function checkFile(path) {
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
  // graspbag's outputs say which image topic each annotation topic overlays (names may be disambiguated).
  const sourceOf = new Map();
  for await (const m of reader.readMetadata({ name: "graspbag.overlays" })) {
    for (const [annotations, image] of m.metadata) sourceOf.set(annotations, image);
  }

  const parsed = new Map(); // channel id -> parser or Error
  const refused = new Map(); // "topic (schema)" -> first error
  const perChannel = {};
  const stamps = new Map(); // image topic -> Set of stamps
  const annotations = []; // [source topic, stamp, kind]
  let messages = 0;
  let undecodable = 0;
  for await (const message of reader.readMessages()) {
    messages += 1;
    const channel = reader.channelsById.get(message.channelId);
    const schema = reader.schemasById.get(channel.schemaId);
    const label = `${channel.topic} (${schema?.name ?? "no schema"}, ${channel.messageEncoding})`;
    if (!parsed.has(channel.id)) {
      try {
        parsed.set(channel.id, parseChannel({ ...channel, schema }));
      } catch (err) {
        parsed.set(channel.id, err);
      }
    }
    const parser = parsed.get(channel.id);
    perChannel[label] = (perChannel[label] ?? 0) + 1;
    let value;
    try {
      if (parser instanceof Error) throw parser;
      value = parser.deserialize(message.data);
    } catch (err) {
      undecodable += 1;
      if (!refused.has(label)) refused.set(label, `${err.message} (first at log time ${message.logTime})`);
      continue;
    }
    if (schema?.name === "foxglove.ImageAnnotations") {
      const m = channel.topic.match(/^\/graspbag(\/.*)\/annotations$/);
      const source = sourceOf.get(channel.topic) ?? (m ? m[1] : channel.topic);
      for (const p of value.points ?? []) annotations.push([source, tsOf(p.timestamp), "points"]);
      for (const t of value.texts ?? []) annotations.push([source, tsOf(t.timestamp), "text"]);
      for (const c of value.circles ?? []) annotations.push([source, tsOf(c.timestamp), "circle"]);
    } else if (IMAGE_TYPES.has(schema?.name) && !channel.topic.endsWith("/heatmap")) {
      const stamp = tsOf(value.header?.stamp ?? value.timestamp);
      if (!stamps.has(channel.topic)) stamps.set(channel.topic, new Set());
      stamps.get(channel.topic).add(stamp === 0n ? message.logTime : stamp);
    }
  }
  await handle.close();
  const unpaired = annotations.filter(([topic, stamp]) => !stamps.get(topic)?.has(stamp));
  const result = {
    file: path,
    messages,
    channels: perChannel,
    undecodable,
    refused: Object.fromEntries(refused),
    image_topics: [...stamps.keys()],
    annotations: annotations.length,
    unpaired: unpaired.length,
    first_unpaired: unpaired.slice(0, 3).map(([t, s, w]) => `${t} ${w} @ ${s}`),
  };
  console.log(JSON.stringify(result));
  return undecodable === 0 && unpaired.length === 0 && messages > 0;
}

const args = process.argv.slice(2);
let ok = true;
if (args[0] === "--schemas") {
  ok = await checkSchemas(args.slice(1));
} else {
  for (const path of args) ok = (await checkFile(path)) && ok;
}
process.exit(ok ? 0 : 1);

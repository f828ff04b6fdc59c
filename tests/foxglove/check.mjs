// Reads an MCAP the way the open-source viewer (Lichtblick) does and checks what a graspbag user would
// see:
// - the file is read through its index when it has one (a summary with chunk indexes and channels),
//   else streamed record by record, as the viewer's MCAP player chooses;
// - every channel is turned into a reader by parseChannel (viewer.mjs); a channel it refuses is left out,
//   and each topic is decoded with the reader of its first channel that parsed (the viewer keeps one
//   decoder per topic), so every message of another schema on that topic fails;
// - every message is decoded; a refused channel's messages and undecodable ones are failures;
// - every ImageAnnotations timestamp equals, to the nanosecond, the stamp of an image on its source
//   topic (how the Image panel pairs annotations with an image).
//
//   node check.mjs OUT.mcap [...]        -> one JSON line per file; exit 0 when all is well
//   node check.mjs --schemas A.json ...  -> runs each JSON Schema through parseJsonSchema
import { open, readFile } from "node:fs/promises";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { loadDecompressHandlers } from "@mcap/support";
import { parseChannel, parseJsonSchema } from "./viewer.mjs";

const ns = (sec, nsec) => BigInt(sec ?? 0) * 1000000000n + BigInt(nsec ?? 0);
const tsOf = (t) => (t ? ns(t.sec ?? t.secs, t.nsec ?? t.nanosec ?? t.nsecs) : 0n);

const IMAGE_TYPES = new Set([
  "sensor_msgs/msg/Image", "sensor_msgs/Image", "sensor_msgs/msg/CompressedImage", "sensor_msgs/CompressedImage",
  "foxglove.RawImage", "foxglove.CompressedImage", "foxglove_msgs/msg/RawImage", "foxglove_msgs/msg/CompressedImage",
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

const sameSchema = (a, b) =>
  a.name === b.name && a.encoding === b.encoding && Buffer.from(a.data).equals(Buffer.from(b.data));

/** The file's channels, schemas, metadata and messages, indexed when the viewer would read it so. */
async function readAll(path, handle) {
  const decompressHandlers = await loadDecompressHandlers();
  const readable = {
    size: async () => BigInt((await handle.stat()).size),
    read: async (offset, length) => {
      const buf = new Uint8Array(Number(length));
      await handle.read(buf, 0, Number(length), Number(offset));
      return buf;
    },
  };
  let reader;
  try {
    reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
  } catch (err) {
    if (!String(err.message).includes("File is not indexed")) throw err;
  }
  if (reader && reader.chunkIndexes.length > 0 && reader.channelsById.size > 0) {
    const metadata = [];
    for await (const m of reader.readMetadata()) metadata.push(m);
    const messages = [];
    for await (const m of reader.readMessages()) messages.push(m);
    return { indexed: true, channels: [...reader.channelsById.values()], schemas: reader.schemasById, metadata, messages };
  }
  // Streamed: the records in file order; a channel or schema id defined twice differently ends the read.
  const stream = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  stream.append(await readFile(path));
  const channels = new Map();
  const schemas = new Map();
  const metadata = [];
  const messages = [];
  for (let record; (record = stream.nextRecord()) != undefined; ) {
    if (record.type === "Schema") {
      const old = schemas.get(record.id);
      if (old && !sameSchema(old, record)) throw new Error(`differing schemas for id ${record.id}`);
      schemas.set(record.id, record);
    } else if (record.type === "Channel") {
      const old = channels.get(record.id);
      if (old && (old.topic !== record.topic || old.schemaId !== record.schemaId)) {
        throw new Error(`differing channel infos for id ${record.id}`);
      }
      channels.set(record.id, record);
    } else if (record.type === "Metadata") {
      metadata.push(record);
    } else if (record.type === "Message") {
      messages.push(record);
    }
  }
  return { indexed: false, channels: [...channels.values()], schemas, metadata, messages };
}

async function checkFile(path) {
  const handle = await open(path, "r");
  const file = await readAll(path, handle);
  // graspbag's outputs say which image topic each annotation topic overlays (names may be disambiguated).
  const sourceOf = new Map();
  for (const m of file.metadata) {
    if (m.name === "graspbag.overlays") for (const [annotations, image] of m.metadata) sourceOf.set(annotations, image);
  }

  const refused = new Map(); // "topic (schema)" -> first error
  const channelError = new Map(); // channel id -> error of parseChannel
  const decoderOf = new Map(); // topic -> {parser, schema} of its first channel that parsed
  const label = (channel, schema) => `${channel.topic} (${schema?.name ?? "no schema"}, ${channel.messageEncoding})`;
  for (const channel of file.channels) {
    const schema = channel.schemaId === 0 ? undefined : file.schemas.get(channel.schemaId);
    try {
      if (channel.schemaId !== 0 && schema == undefined) throw new Error(`Missing schema info for schema id ${channel.schemaId}`);
      const parser = parseChannel({ messageEncoding: channel.messageEncoding, schema });
      if (!decoderOf.has(channel.topic)) decoderOf.set(channel.topic, { parser, schema });
    } catch (err) {
      channelError.set(channel.id, err);
      refused.set(label(channel, schema), err.message);
    }
  }
  const byId = new Map(file.channels.map((c) => [c.id, c]));
  const perChannel = {};
  const stamps = new Map(); // image topic -> Set of stamps
  const annotations = []; // [source topic, stamp, kind]
  let messages = 0;
  let undecodable = 0;
  for (const message of file.messages) {
    messages += 1;
    const channel = byId.get(message.channelId);
    const own = channel ? file.schemas.get(channel.schemaId) : undefined;
    const name = channel ? label(channel, own) : `channel ${message.channelId} (undefined)`;
    perChannel[name] = (perChannel[name] ?? 0) + 1;
    const decoder = channel && !channelError.has(channel.id) ? decoderOf.get(channel.topic) : undefined;
    let value;
    try {
      if (decoder == undefined) throw channelError.get(channel?.id) ?? new Error(`no channel ${message.channelId}`);
      value = decoder.parser.deserialize(message.data);
    } catch (err) {
      undecodable += 1;
      if (!refused.has(name)) refused.set(name, `${err.message} (first at log time ${message.logTime})`);
      continue;
    }
    const schemaName = decoder.schema?.name;
    if (schemaName === "foxglove.ImageAnnotations") {
      const m = channel.topic.match(/^\/graspbag(\/.*)\/annotations$/);
      const source = sourceOf.get(channel.topic) ?? (m ? m[1] : channel.topic);
      for (const p of value.points ?? []) annotations.push([source, tsOf(p.timestamp), "points"]);
      for (const t of value.texts ?? []) annotations.push([source, tsOf(t.timestamp), "text"]);
      for (const c of value.circles ?? []) annotations.push([source, tsOf(c.timestamp), "circle"]);
    } else if (IMAGE_TYPES.has(schemaName) && !channel.topic.endsWith("/heatmap")) {
      const stamp = tsOf(value.header?.stamp ?? value.timestamp);
      if (!stamps.has(channel.topic)) stamps.set(channel.topic, new Set());
      stamps.get(channel.topic).add(stamp === 0n ? message.logTime : stamp);
    }
  }
  await handle.close();
  const unpaired = annotations.filter(([topic, stamp]) => !stamps.get(topic)?.has(stamp));
  const result = {
    file: path,
    indexed: file.indexed,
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
  return undecodable === 0 && refused.size === 0 && unpaired.length === 0 && messages > 0;
}

const args = process.argv.slice(2);
let ok = true;
if (args[0] === "--schemas") {
  ok = await checkSchemas(args.slice(1));
} else {
  for (const path of args) {
    try {
      ok = (await checkFile(path)) && ok;
    } catch (err) {
      // the viewer cannot open the file at all
      console.log(JSON.stringify({ file: path, messages: 0, unreadable: err.message, refused: {}, undecodable: 0, unpaired: 0 }));
      ok = false;
    }
  }
}
process.exit(ok ? 0 : 1);

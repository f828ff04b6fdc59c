// A live viewer of `graspbag run --live`, as Lichtblick's FoxgloveWebSocketPlayer connects: the
// @foxglove/ws-protocol FoxgloveClient over `ws`, offering the subprotocols foxglove.websocket.v1 and
// foxglove.sdk.v1; it asks for the server's parameters when the server has them (how the player starts),
// turns every advertised channel into a reader the way the player does (JSON and ROS schemas as text,
// protobuf and flatbuffer schemas base64) and then with the viewer's rules (viewer.mjs: the same ones the
// MCAP check uses), subscribes to every channel and decodes every message.
//
//   node live.mjs ws://127.0.0.1:PORT           -> when the server closes: one JSON line, per topic the
//                                                 messages received and decoded, the log times
//   node live.mjs ws://127.0.0.1:PORT --stall TOPIC -> subscribes to everything until it has subscribed to
//                                                 TOPIC, then never reads again
//   node live.mjs ws://127.0.0.1:PORT --no-parameters -> never asks for parameters (a plain client: it
//                                                 only subscribes, to channels as they are advertised)
//   node live.mjs ws://127.0.0.1:PORT --leave      -> closes the connection as soon as it is open
import wsProtocol from "@foxglove/ws-protocol";
import { WebSocket } from "ws";
import { parseChannel } from "./viewer.mjs";

const { FoxgloveClient } = wsProtocol;

const [url, mode, stallTopic] = process.argv.slice(2);
const SUBPROTOCOLS = [FoxgloveClient.SUPPORTED_SUBPROTOCOL, "foxglove.sdk.v1"];
const ws = new WebSocket(url, SUBPROTOCOLS);
const client = new FoxgloveClient({ ws });
const text = new TextEncoder();
const readers = new Map(); // subscription id -> {topic, reader}
const topics = {}; // topic -> {received, decoded, failures, first_ns, last_ns, schema}
const refused = [];
let serverInfo;
let parameters = 0;

function base64(s) {
  return new Uint8Array(Buffer.from(s, "base64"));
}

function asViewerChannel(channel) {
  // What FoxgloveWebSocketPlayer does with an advertised channel before parseChannel.
  const enc = channel.schemaEncoding;
  if (channel.encoding === "json" && (enc == undefined || enc === "jsonschema")) {
    return { messageEncoding: "json", schema: { name: channel.schemaName, encoding: "jsonschema", data: text.encode(channel.schema) } };
  }
  if (channel.encoding === "protobuf" && (enc == undefined || enc === "protobuf")) {
    return { messageEncoding: "protobuf", schema: { name: channel.schemaName, encoding: "protobuf", data: base64(channel.schema) } };
  }
  if (channel.encoding === "ros1" && (enc == undefined || enc === "ros1msg")) {
    return { messageEncoding: "ros1", schema: { name: channel.schemaName, encoding: "ros1msg", data: text.encode(channel.schema) } };
  }
  if (channel.encoding === "cdr" && (enc == undefined || ["ros2idl", "ros2msg", "omgidl"].includes(enc))) {
    return { messageEncoding: "cdr", schema: { name: channel.schemaName, encoding: enc ?? "ros2msg", data: text.encode(channel.schema) } };
  }
  throw new Error(`Unsupported combination of message / schema encoding: (${channel.encoding} / ${enc})`);
}

client.on("serverInfo", (info) => {
  serverInfo = info;
  if (mode === "--leave") return ws.close();
  if (mode !== "--no-parameters" && (info.capabilities ?? []).includes("parameters")) {
    client.getParameters([], "get-all-params");
  }
});
client.on("parameterValues", () => {
  parameters += 1;
});
client.on("advertise", (channels) => {
  for (const channel of channels) {
    const t = (topics[channel.topic] ??= { received: 0, decoded: 0, failures: [], first_ns: null, last_ns: null, schema: channel.schemaName });
    let reader;
    try {
      reader = parseChannel(asViewerChannel(channel));
    } catch (error) {
      refused.push({ topic: channel.topic, error: String(error) });
      continue;
    }
    const id = client.subscribe(channel.id);
    readers.set(id, { topic: channel.topic, reader, t });
    if (mode === "--stall" && channel.topic === stallTopic) {
      // A viewer that stops reading: the socket is paused, so the server's send queue fills.
      setTimeout(() => ws._socket?.pause(), 20);
    }
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const entry = readers.get(subscriptionId);
  if (!entry) return;
  const { reader, t } = entry;
  t.received += 1;
  const ns = BigInt(timestamp);
  if (t.first_ns === null || ns < BigInt(t.first_ns)) t.first_ns = ns.toString();
  if (t.last_ns === null || ns > BigInt(t.last_ns)) t.last_ns = ns.toString();
  try {
    reader.deserialize(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
    t.decoded += 1;
  } catch (error) {
    if (t.failures.length < 3) t.failures.push(String(error));
  }
});
client.on("error", (error) => {
  if (mode !== "--stall") console.error(`live client error: ${error}`);
});
ws.on("close", () => {
  console.log(JSON.stringify({ protocol: ws.protocol, server: serverInfo?.name, capabilities: serverInfo?.capabilities, parameters, topics, refused }));
  process.exit(0);
});

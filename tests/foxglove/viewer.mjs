// How the open-source viewer (Lichtblick, the continuation of Foxglove Studio's open code) turns an MCAP
// channel into a message reader: its `parseChannel`, `parseJsonSchema` and `parseProtobufSchema`
// (packages/mcap-support/src in the viewer's source, not published on npm). This file restates their
// rules, written for graspbag's tests, on top of the packages the viewer uses for each encoding:
// protobufjs, @foxglove/rosmsg, @foxglove/ros2idl-parser, @foxglove/rosmsg-serialization and
// @foxglove/rosmsg2-serialization.
//
// The rules, as the viewer applies them:
// - a ros1msg, ros2msg or ros2idl schema with no bytes is refused ("Schema for NAME is empty"), except
//   std_msgs/Empty and std_msgs/msg/Empty;
// - json messages: no schema at all is fine (plain JSON); a schema must be jsonschema; an empty one is
//   no schema; otherwise the root must be "type": "object" ("properties" may be missing: no fields),
//   every field one type string of boolean, string, number, integer, object or array (no type arrays,
//   no null, no $ref); strings may carry contentEncoding base64 only, and base64 fields are decoded
//   when a message is read, so bad base64 fails that message; oneOf only as numeric const alternatives;
// - protobuf: the schema is a FileDescriptorSet; the schema name must be the fully qualified name of a
//   message in it; a repeated bytes field anywhere in the message is refused; Timestamp and Duration
//   become {sec, nsec}, and a message whose seconds exceed 2^53 - 1 fails to decode; 64-bit integers
//   are BigInt;
// - ros1 with ros1msg; cdr with ros2msg or ros2idl (omgidl is not restated: graspbag reads none);
// - any other encoding is refused.
import base64 from "@protobufjs/base64";
import { parseRos2idl } from "@foxglove/ros2idl-parser";
import { parse as parseMessageDefinition } from "@foxglove/rosmsg";
import { MessageReader as Ros1Reader } from "@foxglove/rosmsg-serialization";
import { MessageReader as Ros2Reader } from "@foxglove/rosmsg2-serialization";
import protobuf from "protobufjs";
import "protobufjs/ext/descriptor/index.js";

const EMPTY_SCHEMA_NAMES = new Set(["std_msgs/Empty", "std_msgs/msg/Empty"]);
const MAX_SAFE = BigInt(Number.MAX_SAFE_INTEGER);

function fieldPath(keyPath, name) {
  return keyPath.concat(name).join(".");
}

function integerType(schema) {
  const nonNegative =
    (typeof schema.minimum === "number" && schema.minimum >= 0) ||
    (typeof schema.exclusiveMinimum === "number" && schema.exclusiveMinimum >= 0);
  return nonNegative ? "uint32" : "int32";
}

/**
 * The viewer's JSON Schema subset: throws where the viewer refuses the schema; returns the datatypes and
 * the function the viewer applies to every parsed message (base64 fields decoded, failing on bad data).
 */
export function parseJsonSchema(schema, typeName) {
  const datatypes = new Map();

  function walk(node, name, keyPath) {
    if (node.type !== "object") {
      throw new Error(`Expected "type": "object" for schema ${name}, got ${JSON.stringify(node.type)}`);
    }
    const steps = []; // (value) -> void, applied in place
    const fields = [];
    for (const [field, sub] of Object.entries(node.properties ?? {})) {
      if (Array.isArray(sub.oneOf)) {
        if (!sub.oneOf.every((alt) => typeof alt.const === "number")) {
          throw new Error(`Unsupported type for ${fieldPath(keyPath, field)}: oneOf alternatives must have number values`);
        }
        fields.push({ name: field, type: "uint32" });
        continue;
      }
      switch (sub.type) {
        case "boolean":
          fields.push({ name: field, type: "bool" });
          break;
        case "number":
          fields.push({ name: field, type: "float64" });
          break;
        case "integer":
          fields.push({ name: field, type: integerType(sub) });
          break;
        case "string":
          if (sub.contentEncoding === undefined) {
            fields.push({ name: field, type: "string" });
          } else if (sub.contentEncoding === "base64") {
            fields.push({ name: field, type: "uint8", isArray: true });
            steps.push((value) => {
              const text = value[field];
              if (typeof text !== "string") return;
              const bytes = new Uint8Array(base64.length(text));
              if (base64.decode(text, bytes, 0) !== bytes.byteLength) {
                throw new Error(`Failed to decode base64 data for ${fieldPath(keyPath, field)}`);
              }
              value[field] = bytes;
            });
          } else {
            throw new Error(`Unsupported contentEncoding ${JSON.stringify(sub.contentEncoding)} in ${fieldPath(keyPath, field)}`);
          }
          break;
        case "object": {
          const inner = walk(sub, `${name}.${field}`, keyPath.concat(field));
          steps.push((value) => {
            if (value[field] != undefined && typeof value[field] === "object") inner(value[field]);
          });
          fields.push({ name: field, type: `${name}.${field}`, isComplex: true });
          break;
        }
        case "array": {
          const item = sub.items ?? {};
          if (item.type === "object") {
            const inner = walk(item, `${name}.${field}`, keyPath.concat(field));
            steps.push((value) => {
              if (Array.isArray(value[field])) value[field].forEach((v) => inner(v));
            });
            fields.push({ name: field, type: `${name}.${field}`, isComplex: true, isArray: true });
          } else if (item.type === "string") {
            if (item.contentEncoding !== undefined) {
              throw new Error(`Unsupported contentEncoding ${JSON.stringify(item.contentEncoding)} for array item ${fieldPath(keyPath, field)}`);
            }
            fields.push({ name: field, type: "string", isArray: true });
          } else if (item.type === "boolean" || item.type === "number" || item.type === "integer") {
            const type = item.type === "boolean" ? "bool" : item.type === "number" ? "float64" : integerType(item);
            fields.push({ name: field, type, isArray: true });
          } else {
            throw new Error(`Unsupported type ${JSON.stringify(item.type)} for array item ${fieldPath(keyPath, field)}`);
          }
          break;
        }
        default:
          throw new Error(`Unsupported type ${JSON.stringify(sub.type)} for ${fieldPath(keyPath, field)}`);
      }
    }
    datatypes.set(name, { definitions: fields });
    return (value) => {
      for (const step of steps) step(value);
      return value;
    };
  }

  const postprocess = walk(schema, typeName, []);
  return { datatypes, postprocess };
}

/** Every message type reachable from `type`; throws on what the viewer's datatype conversion refuses. */
function checkProtobufType(type, seen = new Set()) {
  const name = type.fullName.replace(/^\./, "");
  if (seen.has(name)) return seen;
  seen.add(name);
  for (const field of type.fieldsArray) {
    if (field.resolvedType instanceof protobuf.Type) {
      checkProtobufType(field.resolvedType, seen);
    } else if (field.type === "bytes" && field.repeated) {
      throw new Error("Repeated bytes are not currently supported");
    }
  }
  return seen;
}

function timeAsSecNsec(root, name) {
  const type = root.lookup(name);
  if (!(type instanceof protobuf.Type)) return;
  type.setup();
  const original = type.toObject;
  type.toObject = (message, options) => {
    const value = original.call(type, message, options);
    const { seconds, nanos } = value;
    if (typeof seconds !== "bigint" || typeof nanos !== "number") return value;
    if (seconds > MAX_SAFE) {
      throw new Error(`Timestamps with seconds greater than 2^53-1 are not supported (found seconds=${seconds}, nanos=${nanos})`);
    }
    return { sec: Number(seconds), nsec: nanos };
  };
}

function parseProtobuf(schemaName, data) {
  const root = protobuf.Root.fromDescriptor(data, { keepCase: true });
  root.resolveAll();
  const type = root.lookupType(schemaName);
  timeAsSecNsec(root, ".google.protobuf.Timestamp");
  timeAsSecNsec(root, ".google.protobuf.Duration");
  const names = checkProtobufType(type);
  if (!names.has(schemaName)) {
    throw new Error(
      `Protobuf schema does not contain an entry for '${schemaName}'. The schema name should be fully-qualified, e.g. '${type.fullName.replace(/^\./, "")}'.`,
    );
  }
  return {
    deserialize: (bytes) =>
      type.toObject(type.decode(new Uint8Array(bytes.buffer, bytes.byteOffset, bytes.byteLength)), {
        defaults: true,
        longs: BigInt,
      }),
  };
}

function unsupported(channel, expected) {
  const got = channel.schema == undefined ? "no encoding" : `schema encoding '${channel.schema.encoding}'`;
  return new Error(`Message encoding ${channel.messageEncoding} with ${got} is not supported (expected ${expected})`);
}

/** channel = {messageEncoding, schema: {name, encoding, data} | undefined} -> {deserialize(bytes)}. */
export function parseChannel(channel) {
  const text = new TextDecoder();
  const schema = channel.schema;
  if (
    ["ros1msg", "ros2msg", "ros2idl"].includes(schema?.encoding ?? "") &&
    schema.data.length === 0 &&
    !EMPTY_SCHEMA_NAMES.has(schema.name)
  ) {
    throw new Error(`Schema for ${schema.name} is empty`);
  }
  switch (channel.messageEncoding) {
    case "json": {
      if (schema != undefined && schema.encoding !== "jsonschema") {
        throw new Error(
          `Message encoding json with schema encoding '${schema.encoding}' is not supported (expected jsonschema or no schema)`,
        );
      }
      let postprocess = (value) => value;
      if (schema != undefined && schema.data.length > 0) {
        const parsed = JSON.parse(text.decode(schema.data));
        if (typeof parsed !== "object") throw new Error(`Invalid schema, expected JSON object, got ${typeof parsed}`);
        postprocess = parseJsonSchema(parsed, schema.name).postprocess;
      }
      return { deserialize: (bytes) => postprocess(JSON.parse(text.decode(bytes))) };
    }
    case "protobuf":
      if (schema?.encoding !== "protobuf") throw unsupported(channel, "protobuf");
      return parseProtobuf(schema.name, schema.data);
    case "ros1": {
      if (schema?.encoding !== "ros1msg") throw unsupported(channel, "ros1msg");
      const reader = new Ros1Reader(parseMessageDefinition(text.decode(schema.data)));
      return { deserialize: (bytes) => reader.readMessage(bytes) };
    }
    case "cdr": {
      if (schema?.encoding !== "ros2msg" && schema?.encoding !== "ros2idl") {
        throw unsupported(channel, '"ros2msg" or "ros2idl"');
      }
      const source = text.decode(schema.data);
      const definitions =
        schema.encoding === "ros2idl" ? parseRos2idl(source) : parseMessageDefinition(source, { ros2: true });
      const reader = new Ros2Reader(definitions);
      return { deserialize: (bytes) => reader.readMessage(bytes) };
    }
    default:
      throw new Error(`Unsupported encoding ${channel.messageEncoding}`);
  }
}

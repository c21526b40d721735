//! The AsyncAPI 3.0 document of the stream: the WebSocket channel `/v1/stream` and the MQTT
//! channels of `serve --mqtt`, their messages (the start, the blocks, every answer, the valve
//! command) and QoS. What `impactometer asyncapi` writes (committed at
//! `asyncapi/asyncapi.json`) and `GET /asyncapi.json` serves. The payload schemas are the
//! OpenAPI document's components (the same derives), so the two documents cannot disagree.

use serde_json::{json, Map, Value};

/// The answers, as (message name, `type`, payload schema's properties besides `type`, the
/// MQTT QoS they are published with).
fn answers() -> Vec<(&'static str, &'static str, Value, u8)> {
    let idx = json!({"type": "integer", "minimum": 0, "description": "The stream's sample index (from its first sample, 0-based) at which the message was made."});
    let time_s =
        json!({"type": "number", "description": "Time since the stream's first sample (s)."});
    vec![
        (
            "ready",
            "ready",
            json!({
                "map_id": {"type": "string"},
                "sample_rate_hz": {"type": "number"},
                "channels": {"type": "array", "items": {"type": "string"}},
                "samples_to_decide_after_trigger": {"type": "integer", "minimum": 0},
                "decide": {"$ref": "#/components/schemas/Decide"},
                "anytime": {"oneOf": [{"type": "null"}, {"$ref": "#/components/schemas/AnytimeOptions"}]}
            }),
            1,
        ),
        (
            "estimate",
            "estimate",
            json!({
                "sample_index": idx, "estimate": {"$ref": "#/components/schemas/Estimate"}
            }),
            0,
        ),
        (
            "identification",
            "identification",
            json!({
                "sample_index": idx,
                "time_into_impact_s": {"type": "number", "description": "Time from the impact's onset to the decision (s)."},
                "identification": {"$ref": "#/components/schemas/Identification"},
                "valve_strategy": {"oneOf": [{"type": "null"}, {"$ref": "#/components/schemas/Recommendation"}]},
                "known": {"type": "object", "description": "The identification conditioned on what the start message stated (known mass or velocity)."},
                "analysis": {"type": "object", "description": "The instrumented-impact analysis of the samples up to the decision, when asked for."}
            }),
            1,
        ),
        ("valveCommand", "valve_command", Value::Null, 1),
        (
            "notIdentified",
            "not_identified",
            json!({
                "sample_index": idx, "problem": {"$ref": "#/components/schemas/Problem"}
            }),
            1,
        ),
        (
            "contactLost",
            "contact_lost",
            json!({"sample_index": idx, "time_s": time_s}),
            0,
        ),
        (
            "contactRegained",
            "contact_regained",
            json!({"sample_index": idx, "time_s": time_s}),
            0,
        ),
        (
            "impactEnded",
            "impact_ended",
            json!({
                "sample_index": idx,
                "peak_force_n": {"type": "number"},
                "peak_time_s": time_s
            }),
            1,
        ),
    ]
}

/// An answer's payload schema: an object with its `type` and properties.
fn answer_schema(type_: &str, props: &Value) -> Value {
    let tag = json!({"type": "string", "const": type_});
    if props.is_null() {
        // The valve command: its own schema and the tag.
        return json!({"allOf": [
            {"$ref": "#/components/schemas/ValveCommand"},
            {"type": "object", "required": ["type"], "properties": {"type": tag}}
        ]});
    }
    let mut p = Map::new();
    p.insert("type".into(), tag);
    let mut required = vec![json!("type")];
    if let Value::Object(o) = props {
        for (k, v) in o {
            if !matches!(k.as_str(), "known" | "analysis") {
                required.push(json!(k));
            }
            p.insert(k.clone(), v.clone());
        }
    }
    json!({"type": "object", "required": required, "properties": p})
}

fn messages() -> Map<String, Value> {
    let mut m = Map::new();
    m.insert(
        "start".into(),
        json!({
            "name": "start", "title": "Start message",
            "summary": "The stream's first message: its rate, channels and identification options.",
            "contentType": "application/json",
            "payload": {"$ref": "#/components/schemas/StreamStart"}
        }),
    );
    m.insert(
        "jsonBlock".into(),
        json!({
            "name": "jsonBlock", "title": "A block of samples, JSON",
            "summary": "Samples interleaved by channel (f0, a0, f1, a1, ...), any number of them.",
            "contentType": "application/json",
            "payload": {"type": "array", "items": {"type": "number"}}
        }),
    );
    m.insert("f32Block".into(), json!({
        "name": "f32Block", "title": "A block of samples, float32",
        "summary": "Little-endian float32 values interleaved by channel; the length a multiple of 4 x channels.",
        "contentType": "application/octet-stream",
        "payload": {"type": "string", "format": "binary"}
    }));
    for (name, type_, props, _) in answers() {
        m.insert(
            name.into(),
            json!({
                "name": name, "title": type_,
                "contentType": "application/json",
                "payload": answer_schema(type_, &props)
            }),
        );
    }
    m.insert("error".into(), json!({
        "name": "error", "title": "error (MQTT)",
        "summary": "A start or block the service refused; the stream waits for a new start.",
        "contentType": "application/json",
        "payload": answer_schema("error", &json!({"problem": {"$ref": "#/components/schemas/Problem"}}))
    }));
    m
}

fn refs(names: &[&str]) -> Value {
    let mut o = Map::new();
    for n in names {
        o.insert(
            (*n).into(),
            json!({"$ref": format!("#/components/messages/{n}")}),
        );
    }
    Value::Object(o)
}

fn mqtt_binding(qos: u8, retain: bool) -> Value {
    json!({"mqtt": {"qos": qos, "retain": retain, "bindingVersion": "0.2.0"}})
}

/// The MQTT channels and their operations (the service's view: it receives the inbound
/// topics, sends the outbound).
/// The broker entrance's servers: plain TCP or TLS (`mqtts://`).
fn mqtt_servers() -> Value {
    json!([{"$ref": "#/servers/mqtt"}, {"$ref": "#/servers/mqtts"}])
}

fn mqtt(channels: &mut Map<String, Value>, ops: &mut Map<String, Value>) {
    let stream_id =
        json!({"streamId": {"description": "The stream's id: one topic level, 1 to 128 bytes."}});
    let inbound = [
        ("mqttStart", "start", "start", 1, true, "The start message; publish it retained at QoS 1, so that a service that (re)subscribes gets it first. Each start message starts the stream afresh."),
        ("mqttJson", "json", "jsonBlock", 0, false, "Blocks as JSON arrays; QoS 0 recommended (a block re-sent late is worse than a gap)."),
        ("mqttF32", "f32", "f32Block", 0, false, "Blocks as little-endian float32; QoS 0 recommended."),
    ];
    for (ch, leaf, msg, qos, retain, desc) in inbound {
        channels.insert(
            ch.into(),
            json!({
                "address": format!("impactometer/in/{{streamId}}/{leaf}"),
                "description": desc,
                "parameters": stream_id,
                "servers": mqtt_servers(),
                "messages": refs(&[msg])
            }),
        );
        ops.insert(
            format!("{ch}Receive"),
            json!({
                "action": "receive",
                "channel": {"$ref": format!("#/channels/{ch}")},
                "messages": [{"$ref": format!("#/channels/{ch}/messages/{msg}")}],
                "bindings": mqtt_binding(qos, retain)
            }),
        );
    }
    let mut out: Vec<(String, String, u8)> = answers()
        .into_iter()
        .map(|(n, t, _, q)| (n.to_string(), t.to_string(), q))
        .collect();
    out.push(("error".into(), "error".into(), 1));
    for (name, type_, qos) in out {
        let ch = format!("mqttOut{}{}", name[..1].to_uppercase(), &name[1..]);
        channels.insert(
            ch.clone(),
            json!({
                "address": format!("impactometer/out/{{streamId}}/{type_}"),
                "description": format!("The stream's `{type_}` messages, published at QoS {qos}."),
                "parameters": stream_id,
                "servers": mqtt_servers(),
                "messages": refs(&[&name])
            }),
        );
        ops.insert(
            format!("{ch}Send"),
            json!({
                "action": "send",
                "channel": {"$ref": format!("#/channels/{ch}")},
                "messages": [{"$ref": format!("#/channels/{ch}/messages/{name}")}],
                "bindings": mqtt_binding(qos, false)
            }),
        );
    }
}

/// The AsyncAPI document as a value, its schemas taken from `openapi` (the OpenAPI document).
pub fn asyncapi(openapi: &Value) -> Value {
    let names: Vec<&str> = answers().iter().map(|a| a.0).collect();
    let mut ws_names = vec!["start", "jsonBlock", "f32Block"];
    ws_names.extend(&names);
    let mut channels = Map::new();
    channels.insert("stream".into(), json!({
        "address": "/v1/stream",
        "title": "The WebSocket stream",
        "description": "Upgrade GET /v1/stream to a WebSocket. The first message (text) is the start message, then blocks of samples (text frames holding a JSON array, or binary frames of little-endian float32); the server answers with JSON text frames. Close codes: 1007 malformed start or frame, 1009 a frame over 1 MiB, 1002 a protocol violation, 1001 idle for 30 s or the server stopping. See docs/stream.md.",
        "servers": [{"$ref": "#/servers/websocket"}],
        "messages": refs(&ws_names)
    }));
    let in_refs: Vec<Value> = ["start", "jsonBlock", "f32Block"]
        .iter()
        .map(|n| json!({"$ref": format!("#/channels/stream/messages/{n}")}))
        .collect();
    let out_refs: Vec<Value> = names
        .iter()
        .map(|n| json!({"$ref": format!("#/channels/stream/messages/{n}")}))
        .collect();
    let mut ops = Map::new();
    ops.insert(
        "streamReceive".into(),
        json!({
            "action": "receive",
            "channel": {"$ref": "#/channels/stream"},
            "summary": "The client's start message, then its blocks.",
            "messages": in_refs
        }),
    );
    ops.insert("streamSend".into(), json!({
        "action": "send",
        "channel": {"$ref": "#/channels/stream"},
        "summary": "The answers: ready, the estimates, the decision and its valve command, the rest of the impact.",
        "messages": out_refs
    }));
    mqtt(&mut channels, &mut ops);
    let schemas = openapi["components"]["schemas"].clone();
    json!({
        "asyncapi": "3.0.0",
        "info": {
            "title": "impactometer stream",
            "version": env!("CARGO_PKG_VERSION"),
            "description": "On-line impact identification: samples in, estimates, the decision and the valve command out, over the service's WebSocket (GET /v1/stream) or an MQTT broker (serve --mqtt). The payload schemas are the OpenAPI document's (/openapi.json).",
            "license": {"name": "MIT OR Apache-2.0"}
        },
        "defaultContentType": "application/json",
        "servers": {
            "websocket": {"host": "127.0.0.1:8080", "protocol": "ws", "description": "The service itself (serve --addr)."},
            "mqtt": {"host": "127.0.0.1:1883", "protocol": "mqtt", "protocolVersion": "3.1.1",
                     "description": "The broker given at serve --mqtt mqtt://... (plain TCP; user and password when the broker asks them). Topics under --mqtt-prefix (impactometer).",
                     "security": [{"$ref": "#/components/securitySchemes/userPassword"}]},
            "mqtts": {"host": "127.0.0.1:8883", "protocol": "secure-mqtt", "protocolVersion": "3.1.1",
                     "description": "The broker given at serve --mqtt mqtts://... (TLS 1.2 or 1.3; the broker's certificate verified against --mqtt-ca, else the system's CA bundle, and its name against the URL's host). User and password inside TLS when the broker asks them; a client certificate (--mqtt-cert, --mqtt-key) when it requires one.",
                     "security": [{"$ref": "#/components/securitySchemes/userPassword"}, {"$ref": "#/components/securitySchemes/clientCertificate"}]}
        },
        "channels": channels,
        "operations": ops,
        "components": {
            "messages": messages(),
            "schemas": schemas,
            "securitySchemes": {
                "userPassword": {"type": "userPassword", "description": "The broker's user and password (--mqtt-user, --mqtt-password), when it asks them."},
                "clientCertificate": {"type": "X509", "description": "Over mqtts: a client certificate and key (--mqtt-cert, --mqtt-key), for a broker that requires one (mutual TLS); the user and password may be asked as well."}
            }
        }
    })
}

/// The AsyncAPI document as pretty JSON (what `impactometer asyncapi` writes).
pub fn asyncapi_json() -> String {
    let openapi: Value = serde_json::from_str(&super::openapi_json()).unwrap_or(Value::Null);
    let mut s = serde_json::to_string_pretty(&asyncapi(&openapi))
        .unwrap_or_else(|e| format!("{{\"error\": \"{e}\"}}"));
    s.push('\n');
    s
}

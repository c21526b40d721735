//! The AsyncAPI document of the stream: committed without drift, every `$ref` resolving, every
//! message the stream sends described, served and linked.

use impactometer::api::{self, Config};
use serde_json::{json, Value};

use crate::common::live::{example, over_ws, start_of};
use crate::common::{send, start};

fn resolve<'a>(doc: &'a Value, r: &str) -> Option<&'a Value> {
    doc.pointer(r.strip_prefix('#')?)
}

fn each_ref(v: &Value, out: &mut Vec<String>) {
    match v {
        Value::Object(o) => {
            if let Some(Value::String(r)) = o.get("$ref") {
                out.push(r.clone());
            }
            o.values().for_each(|x| each_ref(x, out));
        }
        Value::Array(a) => a.iter().for_each(|x| each_ref(x, out)),
        _ => {}
    }
}

#[test]
fn the_committed_asyncapi_document_is_the_generated_one_and_its_refs_resolve() {
    let committed = std::fs::read_to_string(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/asyncapi/asyncapi.json"
    ))
    .unwrap_or_default();
    assert!(
        committed == api::asyncapi::asyncapi_json(),
        "asyncapi/asyncapi.json drifted: run `impactometer asyncapi -o asyncapi/asyncapi.json`"
    );
    let doc: Value = serde_json::from_str(&committed).unwrap();
    assert_eq!(doc["asyncapi"], "3.0.0");
    let mut refs = Vec::new();
    each_ref(&doc, &mut refs);
    assert!(refs.len() > 50);
    for r in &refs {
        assert!(resolve(&doc, r).is_some(), "{r} does not resolve");
    }
    // The schemas are the OpenAPI document's.
    let openapi: Value = serde_json::from_str(&api::openapi_json()).unwrap();
    assert_eq!(
        doc["components"]["schemas"],
        openapi["components"]["schemas"]
    );
    assert!(doc["components"]["schemas"]["ValveCommand"].is_object());
    // The broker entrance over plain TCP and over TLS, on every MQTT channel.
    assert_eq!(doc["servers"]["mqtts"]["protocol"], "secure-mqtt");
    let mqtt_channels: Vec<&Value> = doc["channels"]
        .as_object()
        .unwrap()
        .iter()
        .filter(|(k, _)| k.starts_with("mqtt"))
        .map(|(_, v)| v)
        .collect();
    assert!(mqtt_channels.len() > 5);
    for ch in mqtt_channels {
        assert_eq!(
            ch["servers"],
            json!([{"$ref": "#/servers/mqtt"}, {"$ref": "#/servers/mqtts"}])
        );
    }
}

/// The `type` each message of a channel names.
fn types_of(doc: &Value, channel: &str) -> Vec<String> {
    doc["channels"][channel]["messages"]
        .as_object()
        .unwrap()
        .values()
        .filter_map(|m| {
            let m = resolve(doc, m["$ref"].as_str()?)?;
            let p = &m["payload"];
            let props = p["properties"]["type"]["const"]
                .as_str()
                .or_else(|| p["allOf"][1]["properties"]["type"]["const"].as_str())?;
            Some(props.to_string())
        })
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn every_message_the_stream_sends_is_described_and_the_document_is_served_and_linked() {
    let srv = start(Config::default()).await;
    let doc: Value = serde_json::from_str(&api::asyncapi::asyncapi_json()).unwrap();
    let described = types_of(&doc, "stream");
    let trace = example();
    let sent = over_ws(srv.addr, &start_of(&trace, json!({})), &trace).await;
    for m in &sent {
        let t = m["type"].as_str().unwrap();
        assert!(
            described.iter().any(|d| d == t),
            "{t} is not in the document"
        );
    }
    for t in [
        "ready",
        "identification",
        "valve_command",
        "impact_ended",
        "not_identified",
    ] {
        assert!(described.iter().any(|d| d == t), "{t}");
    }
    // Each outbound MQTT channel names its type in its address.
    for (name, ch) in doc["channels"].as_object().unwrap() {
        if name.starts_with("mqttOut") {
            let types = types_of(&doc, name);
            assert_eq!(types.len(), 1, "{name}");
            let address = ch["address"].as_str().unwrap();
            assert_eq!(
                address,
                format!("impactometer/out/{{streamId}}/{}", types[0])
            );
        }
    }
    let r = send(srv.addr, "GET", "/asyncapi.json", &[], b"").await;
    assert_eq!(r.status, 200);
    assert_eq!(r.json(), doc);
    let page = send(srv.addr, "GET", "/api", &[], b"").await;
    assert!(String::from_utf8_lossy(&page.body).contains("href=\"/asyncapi.json\""));
    let openapi = send(srv.addr, "GET", "/openapi.json", &[], b"")
        .await
        .json();
    let d = openapi["paths"]["/v1/stream"]["get"]["responses"]["101"]["description"]
        .as_str()
        .unwrap();
    assert!(d.contains("/asyncapi.json"), "{d}");
}

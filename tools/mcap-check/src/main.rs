//! mcap-check: an independent reader (the Rust `mcap` crate) for proteus-edge logs.
//!
//! Usage: mcap-check FILE.mcap [--dump TOPIC]...
//! Prints one JSON object: message counts per topic, chunks and chunk CRCs checked, whether the
//! summary (footer, statistics, chunk indexes) is present and agrees with the data. Exits 1 with
//! {"ok": false, "error": …} when the file is damaged (bad CRC, truncation, bad magic).
//! With --dump, "dump" holds every message of those topics as this reader found it (log time,
//! data in hex) and the schema of each (name, encoding, data in hex), for a decoder outside.
use std::collections::BTreeMap;
use std::process::ExitCode;

use mcap::read::{LinearReader, MessageStream, Options, Summary};
use mcap::records::Record;
use serde_json::json;

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

fn check(buf: &[u8], dump: &[String]) -> Result<serde_json::Value, String> {
    // 1. Every message, through chunk decompression with chunk CRCs validated.
    let mut per_topic: BTreeMap<String, u64> = BTreeMap::new();
    let mut total: u64 = 0;
    let mut last_log_time: BTreeMap<String, u64> = BTreeMap::new();
    let mut out_of_order: u64 = 0;
    let mut dumped: Vec<serde_json::Value> = Vec::new();
    let mut schemas: BTreeMap<String, serde_json::Value> = BTreeMap::new();
    let stream = MessageStream::new_with_options(buf, Options::ValidateChunkCrcs.into())
        .map_err(|e| format!("cannot open: {e}"))?;
    for message in stream {
        let message = message.map_err(|e| format!("after {total} messages: {e}"))?;
        let topic = message.channel.topic.clone();
        if let Some(prev) = last_log_time.get(&topic) {
            if message.log_time < *prev {
                out_of_order += 1;
            }
        }
        last_log_time.insert(topic.clone(), message.log_time);
        if dump.contains(&topic) {
            let schema = message.channel.schema.as_ref();
            if let Some(s) = schema {
                schemas.entry(s.id.to_string()).or_insert_with(|| json!({
                    "name": s.name, "encoding": s.encoding, "data": hex(&s.data)}));
            }
            dumped.push(json!({
                "topic": topic, "log_time": message.log_time,
                "schema_id": schema.map(|s| s.id), "data": hex(&message.data)}));
        }
        *per_topic.entry(topic).or_insert(0) += 1;
        total += 1;
    }

    // 2. The chunk records themselves: how many, how many carry a CRC (checked above).
    let mut chunks: u64 = 0;
    let mut chunk_crcs: u64 = 0;
    let mut compressions: BTreeMap<String, u64> = BTreeMap::new();
    let mut data_end = false;
    for record in LinearReader::new(buf).map_err(|e| format!("cannot open: {e}"))? {
        match record.map_err(|e| format!("record: {e}"))? {
            Record::Chunk { header, .. } => {
                chunks += 1;
                if header.uncompressed_crc != 0 {
                    chunk_crcs += 1;
                }
                let name = if header.compression.is_empty() { "none".to_string() } else { header.compression.clone() };
                *compressions.entry(name).or_insert(0) += 1;
            }
            Record::DataEnd(_) => data_end = true,
            _ => {}
        }
    }

    // 3. The summary section, and whether it agrees with what was read.
    let summary = Summary::read(buf).map_err(|e| format!("summary: {e}"))?;
    let (summary_present, stats) = match &summary {
        Some(s) => (true, s.stats.clone()),
        None => (false, None),
    };
    let chunk_indexes = summary.as_ref().map(|s| s.chunk_indexes.len()).unwrap_or(0);
    if let Some(st) = &stats {
        if st.message_count != total {
            return Err(format!("statistics say {} messages, read {}", st.message_count, total));
        }
        if st.chunk_count as u64 != chunks {
            return Err(format!("statistics say {} chunks, read {}", st.chunk_count, chunks));
        }
    }
    if summary_present && chunk_indexes as u64 != chunks {
        return Err(format!("summary indexes {} chunks, file has {}", chunk_indexes, chunks));
    }
    let mut report = json!({
        "ok": true,
        "reader": "rust mcap crate",
        "messages": total,
        "topics": per_topic,
        "chunks": chunks,
        "chunk_crcs_checked": chunk_crcs,
        "compression": compressions,
        "data_end": data_end,
        "summary_present": summary_present,
        "statistics_present": stats.is_some(),
        "chunk_indexes": chunk_indexes,
        "out_of_order_per_topic": out_of_order,
    });
    if !dump.is_empty() {
        report["dump"] = json!({"schemas": schemas, "messages": dumped});
    }
    Ok(report)
}

fn main() -> ExitCode {
    let usage = || {
        eprintln!("usage: mcap-check FILE.mcap [--dump TOPIC]...");
        ExitCode::from(2)
    };
    let args: Vec<String> = std::env::args().collect();
    let mut dump: Vec<String> = Vec::new();
    let mut files: Vec<&String> = Vec::new();
    let mut rest = args[1..].iter();
    while let Some(a) = rest.next() {
        if a == "--dump" {
            match rest.next() {
                Some(t) => dump.push(t.clone()),
                None => return usage(),
            }
        } else {
            files.push(a);
        }
    }
    if files.len() != 1 {
        return usage();
    }
    let buf = match std::fs::read(files[0]) {
        Ok(b) => b,
        Err(e) => {
            println!("{}", json!({"ok": false, "error": format!("{}: {e}", files[0])}));
            return ExitCode::from(1);
        }
    };
    match check(&buf, &dump) {
        Ok(report) => {
            println!("{report}");
            ExitCode::SUCCESS
        }
        Err(error) => {
            println!("{}", json!({"ok": false, "error": error}));
            ExitCode::from(1)
        }
    }
}

//! `allfocus info`: the adapters wgpu sees and what `--backend auto` picks.

use allfocus::gpu::{auto_adapter, list_adapters, AdapterSummary, AutoPick};
use anyhow::Result;
use serde::Serialize;

#[derive(Debug, clap::Args)]
pub struct InfoArgs {
    /// Print one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct AutoChoice {
    backend: &'static str,
    adapter: Option<String>,
    reason: String,
}

#[derive(Serialize)]
struct Info {
    adapters: Vec<AdapterSummary>,
    auto: AutoChoice,
}

pub fn run(args: InfoArgs) -> Result<()> {
    let adapters = list_adapters();
    let auto = match auto_adapter() {
        // The same reason `Stacker::new(_, Backend::Auto)` records.
        AutoPick::Hardware(ctx) => AutoChoice {
            backend: "gpu",
            adapter: Some(ctx.adapter_name()),
            reason: "auto: hardware GPU found".into(),
        },
        AutoPick::Cpu(reason) => AutoChoice {
            backend: "cpu",
            adapter: None,
            reason,
        },
    };
    let info = Info { adapters, auto };
    if args.json {
        say!("{}", serde_json::to_string(&info)?);
        return Ok(());
    }
    if info.adapters.is_empty() {
        say!("wgpu sees no adapter");
    } else {
        say!("wgpu adapters:");
    }
    for (i, a) in info.adapters.iter().enumerate() {
        say!("  [{i}] {} ({}, {})", a.name, a.backend, a.device_type);
        say!("      driver: {}", a.driver);
        say!(
            "      max storage binding {}, max buffer {}, workgroup x ≤ {}, ≤ {} invocations",
            mib(a.max_storage_buffer_binding_size),
            mib(a.max_buffer_size),
            a.max_compute_workgroup_size_x,
            a.max_compute_invocations_per_workgroup
        );
    }
    say!(
        "auto picks: {}{} ({})",
        info.auto.backend,
        info.auto
            .adapter
            .as_deref()
            .map(|a| format!(" [{a}]"))
            .unwrap_or_default(),
        info.auto.reason
    );
    Ok(())
}

fn mib(bytes: u64) -> String {
    format!("{:.0} MiB", bytes as f64 / (1024.0 * 1024.0))
}

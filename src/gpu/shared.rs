//! One GPU context per adapter per process: the contexts every stacker of
//! `Backend::Gpu` / `Backend::Auto` shares ([`shared_context`],
//! [`auto_context`]), opened on first use and kept until the process ends,
//! and the adapter a process selected by name ([`select_adapter`], the CLI's
//! `--adapter NAME`). Adapters are probed once per selection: what `Auto`
//! found, the CPU and its reason included, is kept too. A device the caller
//! made ([`GpuContext::from_device`], [`crate::Stacker::with_gpu`]) is not
//! part of this and works as before.

use std::sync::{Arc, Mutex};

use super::{auto_candidate, best_of, matching, GpuContext};
use crate::error::{Error, Result};
use crate::pool::lock;

/// An adapter's identity: name, backend, vendor and device ids.
type AdapterKey = (String, wgpu::Backend, u32, u32);

fn key(info: &wgpu::AdapterInfo) -> AdapterKey {
    (info.name.clone(), info.backend, info.vendor, info.device)
}

/// What `Auto` found: a hardware GPU, or why the CPU.
type AutoFound = std::result::Result<Arc<GpuContext>, String>;

struct Shared {
    /// The adapter [`select_adapter`] named.
    selected: Option<String>,
    /// The open contexts, one per adapter.
    contexts: Vec<(AdapterKey, Arc<GpuContext>)>,
    /// The adapter `Gpu` opened, per selection.
    gpu: Vec<(Option<String>, Arc<GpuContext>)>,
    /// What `Auto` found, per selection.
    auto: Vec<(Option<String>, AutoFound)>,
}

static SHARED: Mutex<Shared> = Mutex::new(Shared {
    selected: None,
    contexts: Vec::new(),
    gpu: Vec::new(),
    auto: Vec::new(),
});

impl Shared {
    /// The context of `adapter`, opened now if it is not open yet.
    fn context(&mut self, adapter: &wgpu::Adapter) -> Result<Arc<GpuContext>> {
        let k = key(&adapter.get_info());
        if let Some((_, ctx)) = self.contexts.iter().find(|(c, _)| *c == k) {
            return Ok(ctx.clone());
        }
        let ctx = Arc::new(GpuContext::open(adapter)?);
        self.contexts.push((k, ctx.clone()));
        Ok(ctx)
    }
}

/// Selects, for the rest of the process, the adapter `Backend::Gpu` and
/// `Backend::Auto` use: the preferred one (discrete, integrated, virtual,
/// other, software) of those whose name holds `name`, case-insensitively
/// (a substring of a name `allfocus info` lists). Returns that adapter's
/// name; an error, naming the adapters there are, when none matches.
pub fn select_adapter(name: &str) -> Result<String> {
    let found = best_of(matching(Some(name))).ok_or_else(|| {
        let names: Vec<String> = super::list_adapters().into_iter().map(|a| a.name).collect();
        Error::NoAdapter(format!(
            " whose name holds \"{name}\" (adapters: {})",
            if names.is_empty() {
                "none".to_string()
            } else {
                names.join(", ")
            }
        ))
    })?;
    lock(&SHARED).selected = Some(name.to_string());
    Ok(found.get_info().name)
}

/// The adapter name [`select_adapter`] selected, if any.
pub fn selected_adapter() -> Option<String> {
    lock(&SHARED).selected.clone()
}

/// The process's context of the adapter `Backend::Gpu` uses: the selected
/// one ([`select_adapter`]) or the best, software or not. Opened once; an
/// error is not kept (the next call tries again).
pub fn shared_context() -> Result<Arc<GpuContext>> {
    let mut s = lock(&SHARED);
    let selected = s.selected.clone();
    if let Some((_, ctx)) = s.gpu.iter().find(|(q, _)| *q == selected) {
        return Ok(ctx.clone());
    }
    let adapter = best_of(matching(selected.as_deref())).ok_or_else(|| {
        Error::NoAdapter(match &selected {
            Some(name) => format!(" whose name holds \"{name}\""),
            None => " (Vulkan, Metal or DX12)".into(),
        })
    })?;
    let ctx = s.context(&adapter)?;
    s.gpu.push((selected, ctx.clone()));
    Ok(ctx)
}

/// What `Backend::Auto` runs on, found once per process (and selection): the
/// shared context of a hardware GPU, or the reason it runs on the CPU (see
/// [`super::auto_adapter`]).
pub fn auto_context() -> AutoFound {
    let mut s = lock(&SHARED);
    let selected = s.selected.clone();
    if let Some((_, found)) = s.auto.iter().find(|(q, _)| *q == selected) {
        return found.clone();
    }
    let found = auto_candidate(selected.as_deref()).and_then(|adapter| {
        s.context(&adapter)
            .map_err(|e| format!("auto: {} could not be opened: {e}", adapter.get_info().name))
    });
    s.auto.push((selected, found.clone()));
    found
}

#[cfg(test)]
mod tests {
    use super::super::name_matches;

    #[test]
    fn adapter_names_match_case_insensitive_substrings() {
        let name = "llvmpipe (LLVM 15.0.6, 256 bits)";
        assert!(name_matches(name, "llvmpipe"));
        assert!(name_matches(name, "LLVMPIPE"));
        assert!(name_matches(name, "LLVM 15"));
        assert!(!name_matches(name, "nvidia"));
    }
}

//! The one way a kernel is made: a [`KernelSource`] names a WGSL file of `shaders/`, its entry
//! point, its uniform (a Rust struct declared with [`uniform!`](crate::uniform)), and how the
//! file is specialised:
//! - **override constants** (`override EPI: u32 = 0u;`), set when the pipeline is created;
//! - **defines**: `{{NAME}}` replaced by a value, for what WGSL needs at module scope as a
//!   `const` (array lengths, workgroup sizes);
//! - **sections**: the lines after a `//#name` marker, up to the next marker or `//#end`, kept or
//!   dropped (alternative code paths: vec4 or scalar loads, f16 or f32 staging).
//!
//! Every define must be used and every placeholder filled; every section marker must be decided.
//! The specialisation also makes the kernel's [`key`](KernelSource::key): the pipeline label, the
//! cache key (a kernel is compiled once per device, in [`Gpu`]'s kernel cache) and the file name
//! `travpro kernels --dump` writes.

use super::{Access, Kernel};
use crate::gpu::Gpu;
use anyhow::{bail, Result};

/// One field of a uniform struct as Rust lays it out.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UniformField {
    pub name: &'static str,
    pub offset: usize,
    pub size: usize,
    /// the Rust type (`u32`, `f32`, `[u32; 2]`, …)
    pub ty: &'static str,
}

/// A uniform struct's Rust layout: what the kernel's WGSL `struct Params` must match (the test
/// `tests/kernels.rs` reflects every kernel with naga and compares).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct UniformLayout {
    pub name: &'static str,
    pub size: usize,
    pub fields: Vec<UniformField>,
}

/// A `#[repr(C)]` uniform struct (declared with [`uniform!`](crate::uniform)).
pub trait Uniform: bytemuck::Pod {
    fn layout() -> UniformLayout;
}

#[doc(hidden)]
pub fn field_info<P, T>(_: fn(&P) -> &T) -> (usize, &'static str) {
    (std::mem::size_of::<T>(), std::any::type_name::<T>())
}

/// Declares an op's uniform struct once: the `#[repr(C)]` Rust struct (Pod, Default, Debug) and
/// its [`Uniform`] layout, which the kernel's WGSL `struct Params` is checked against.
#[macro_export]
macro_rules! uniform {
    (
        $(#[$meta:meta])*
        pub struct $name:ident {
            $( $(#[$fmeta:meta])* pub $field:ident : $ty:ty ),* $(,)?
        }
    ) => {
        $(#[$meta])*
        #[repr(C)]
        #[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable, Default, Debug)]
        pub struct $name {
            $( $(#[$fmeta])* pub $field: $ty ),*
        }

        impl $crate::ops::source::Uniform for $name {
            fn layout() -> $crate::ops::source::UniformLayout {
                $crate::ops::source::UniformLayout {
                    name: stringify!($name),
                    size: std::mem::size_of::<$name>(),
                    fields: vec![$({
                        let (size, ty) =
                            $crate::ops::source::field_info(|p: &$name| &p.$field);
                        $crate::ops::source::UniformField {
                            name: stringify!($field),
                            offset: std::mem::offset_of!($name, $field),
                            size,
                            ty,
                        }
                    }),*],
                }
            }
        }
    };
}

/// One kernel: a WGSL template and its specialisation (see the module docs).
#[derive(Clone, Debug)]
pub struct KernelSource {
    op: &'static str,
    template: &'static str,
    entry: &'static str,
    defines: Vec<(&'static str, String)>,
    sections: Vec<(&'static str, bool)>,
    constants: Vec<(&'static str, f64)>,
    storage: Vec<Access>,
    trusted: bool,
    uniform: UniformLayout,
}

impl KernelSource {
    /// `template` (a `shaders/` file) at `entry`, with uniform `P` at binding 0 and `storage`
    /// buffers at bindings 1.., compiled with runtime bounds checks.
    pub fn new<P: Uniform>(
        op: &'static str,
        template: &'static str,
        entry: &'static str,
        storage: &[Access],
    ) -> KernelSource {
        KernelSource {
            op,
            template,
            entry,
            defines: Vec::new(),
            sections: Vec::new(),
            constants: Vec::new(),
            storage: storage.to_vec(),
            trusted: false,
            uniform: P::layout(),
        }
    }

    /// Compiled without runtime bounds checks: only for kernels that guard every buffer access
    /// themselves (and whose callers check the buffer sizes).
    pub fn trusted(mut self) -> KernelSource {
        self.trusted = true;
        self
    }

    /// Another entry point of the same specialised module.
    pub fn entry(mut self, entry: &'static str) -> KernelSource {
        self.entry = entry;
        self
    }

    /// `{{name}}` → `value`.
    pub fn define(mut self, name: &'static str, value: impl std::fmt::Display) -> KernelSource {
        self.defines.push((name, value.to_string()));
        self
    }

    /// Keeps (or drops) the lines of section `name`.
    pub fn section(mut self, name: &'static str, keep: bool) -> KernelSource {
        self.sections.push((name, keep));
        self
    }

    /// Keeps section `a` and drops `b` when `use_a`, the other way round otherwise.
    pub fn either(self, a: &'static str, b: &'static str, use_a: bool) -> KernelSource {
        self.section(a, use_a).section(b, !use_a)
    }

    /// Sets override constant `name` when the pipeline is created.
    pub fn constant(mut self, name: &'static str, value: f64) -> KernelSource {
        self.constants.push((name, value));
        self
    }

    pub fn entry_point(&self) -> &'static str {
        self.entry
    }

    pub fn constants(&self) -> &[(&'static str, f64)] {
        &self.constants
    }

    pub fn uniform(&self) -> &UniformLayout {
        &self.uniform
    }

    pub fn is_trusted(&self) -> bool {
        self.trusted
    }

    /// `op.entry`, then each define (`NAME=value`; a long value as a hash of it), each kept
    /// section and each override constant, in the order given: the pipeline label, the cache key
    /// and the dump's file name.
    pub fn key(&self) -> String {
        let mut key = format!("{}.{}", self.op, self.entry);
        for (name, value) in &self.defines {
            let short = value.len() <= 24
                && value
                    .chars()
                    .all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-');
            if short {
                key += &format!(".{name}={value}");
            } else {
                key += &format!(".{name}#{:016x}", fnv1a(value.as_bytes()));
            }
        }
        for (name, keep) in &self.sections {
            if *keep {
                key += &format!(".{name}");
            }
        }
        for (name, value) in &self.constants {
            key += &format!(".{name}={value}");
        }
        key
    }

    /// The specialised kernel, before the shared math is added: sections chosen, defines
    /// substituted. Errors on an undecided section marker, a section or define not in the
    /// template, or a placeholder left over.
    pub fn wgsl(&self) -> Result<String> {
        let key = self.key();
        let mut out = String::with_capacity(self.template.len());
        let mut keep = true;
        let mut seen = vec![false; self.sections.len()];
        for line in self.template.lines() {
            let t = line.trim();
            if let Some(name) = t.strip_prefix("//#") {
                if name == "end" {
                    keep = true;
                    continue;
                }
                let Some(i) = self.sections.iter().position(|(n, _)| *n == name) else {
                    bail!("kernel {key}: section //#{name} is neither kept nor dropped");
                };
                seen[i] = true;
                keep = self.sections[i].1;
                continue;
            }
            if keep {
                out.push_str(line);
                out.push('\n');
            }
        }
        if let Some(i) = seen.iter().position(|s| !s) {
            bail!(
                "kernel {key}: no section //#{} in the template",
                self.sections[i].0
            );
        }
        for (name, value) in &self.defines {
            let placeholder = format!("{{{{{name}}}}}");
            if !out.contains(&placeholder) {
                bail!("kernel {key}: no {placeholder} in the template");
            }
            out = out.replace(&placeholder, value);
        }
        if let Some(at) = out.find("{{") {
            let rest = &out[at..];
            let end = rest.find("}}").map_or(rest.len(), |e| e + 2);
            bail!("kernel {key}: placeholder {} left unfilled", &rest[..end]);
        }
        Ok(out)
    }

    /// The complete module as the device receives it (directives, shared math, kernel).
    pub fn full_wgsl(&self) -> Result<String> {
        Ok(super::with_common(&self.wgsl()?))
    }

    /// The compiled kernel, from `gpu`'s kernel cache (compiled there on first use).
    pub fn compile(&self, gpu: &Gpu) -> Result<Kernel> {
        let key = self.key();
        let cache_key = format!(
            "{key}|{}|{:?}",
            if self.trusted { "unchecked" } else { "checked" },
            self.storage
        );
        let (pipeline, layout) = gpu.kernel_cache(&cache_key, || {
            let source = self.wgsl()?;
            gpu.record_kernel(crate::gpu::CompiledKernel {
                name: key.clone(),
                wgsl: super::with_common(&source),
                entry: self.entry.to_string(),
                constants: self
                    .constants
                    .iter()
                    .map(|&(n, v)| (n.to_string(), v))
                    .collect(),
            });
            let kernel = Kernel::build(
                gpu,
                &key,
                &source,
                self.entry,
                &self.constants,
                &self.storage,
                self.trusted,
            )?;
            Ok((kernel.pipeline, kernel.layout))
        })?;
        Ok(Kernel {
            name: key,
            pipeline,
            layout,
            storage: self.storage.clone(),
            uniform_size: self.uniform.size,
        })
    }
}

/// FNV-1a, 64 bits: a stable short name for a long define.
fn fnv1a(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x0100_0000_01b3);
    }
    h
}

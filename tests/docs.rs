//! The user guide (`docs/`, an mdBook) and the generated CLI documentation cannot drift from the code:
//! the command reference is the binary's own `--help` text, shell completions and the man pages come
//! from the same clap definition, and the numbers the guide states about the code are checked here.
//!
//! `TRAVPRO_BLESS=1 cargo test --release --test docs` rewrites `docs/src/reference/cli.md` after a
//! change to the CLI; without it the test fails and says so.

use std::path::{Path, PathBuf};
use std::process::Command;

fn travpro(args: &[&str]) -> String {
    let o = Command::new(env!("CARGO_BIN_EXE_travpro"))
        .args(args)
        .output()
        .expect("run travpro");
    assert!(
        o.status.success(),
        "travpro {args:?}: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).expect("utf-8 output")
}

fn repo(p: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(p)
}

/// The subcommands `travpro --help` lists (clap's `help` excluded).
fn subcommands() -> Vec<String> {
    let help = travpro(&["--help"]);
    let list = help
        .split("Commands:\n")
        .nth(1)
        .expect("a Commands: section");
    list.lines()
        .take_while(|l| !l.trim().is_empty())
        .filter_map(|l| l.split_whitespace().next())
        .filter(|c| *c != "help")
        .map(str::to_owned)
        .collect()
}

/// The command reference as the binary describes itself.
fn cli_reference() -> String {
    let mut md = String::from(
        "# Command reference\n\n\
         Every command's `--help`, as this version of the binary prints it (generated: `tests/docs.rs` \
         fails when this page and the binary differ; `TRAVPRO_BLESS=1 cargo test --release --test docs` \
         rewrites it). `travpro man` prints the same as a manual page, `travpro completions SHELL` a \
         completion script. Exit codes: [Exit codes](exit-codes.md).\n\n## `travpro`\n\n```text\n",
    );
    md += &travpro(&["--help"]);
    md += "```\n";
    for c in subcommands() {
        md += &format!("\n## `travpro {c}`\n\n```text\n");
        md += &travpro(&[&c, "--help"]);
        md += "```\n";
    }
    md
}

#[test]
fn the_command_reference_is_the_binarys_help() {
    let page = repo("docs/src/reference/cli.md");
    let want = cli_reference();
    if std::env::var_os("TRAVPRO_BLESS").is_some() {
        std::fs::write(&page, &want).unwrap();
    }
    let have = std::fs::read_to_string(&page).unwrap_or_default();
    assert!(
        have == want,
        "{} differs from the binary's --help: run `TRAVPRO_BLESS=1 cargo test --release --test docs` \
         and commit the page",
        page.display()
    );
}

#[test]
fn every_command_has_its_section_in_the_reference() {
    let page = std::fs::read_to_string(repo("docs/src/reference/cli.md")).unwrap();
    let cmds = subcommands();
    for c in ["score", "eval", "adapt", "completions", "man"] {
        assert!(cmds.iter().any(|x| x == c), "{c} missing from {cmds:?}");
    }
    for c in &cmds {
        assert!(
            page.contains(&format!("\n## `travpro {c}`\n")),
            "no section for {c}"
        );
    }
}

#[test]
fn bash_completion_parses_and_completes_every_command() {
    let script = travpro(&["completions", "bash"]);
    let tmp = tempfile::tempdir().unwrap();
    let file = tmp.path().join("travpro.bash");
    std::fs::write(&file, &script).unwrap();
    // bash itself: the script loads, and completing `travpro s` offers score and selftest
    let probe = format!(
        "source {}; COMP_WORDS=(travpro s); COMP_CWORD=1; _travpro travpro s travpro; \
         printf '%s\\n' \"${{COMPREPLY[@]}}\"",
        file.display()
    );
    let o = Command::new("bash").args(["-c", &probe]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let offered = String::from_utf8_lossy(&o.stdout);
    let offered: Vec<&str> = offered.lines().collect();
    assert!(
        offered.contains(&"score") && offered.contains(&"selftest"),
        "{offered:?}"
    );
    assert!(!offered.contains(&"eval"), "{offered:?}");
    for c in subcommands() {
        assert!(script.contains(&c), "bash completion lacks {c}");
    }
}

#[test]
fn zsh_and_fish_completions_name_every_command() {
    let zsh = travpro(&["completions", "zsh"]);
    assert!(zsh.starts_with("#compdef travpro"), "{}", &zsh[..40]);
    let fish = travpro(&["completions", "fish"]);
    assert!(fish.contains("complete -c travpro"));
    for c in subcommands() {
        assert!(zsh.contains(&format!("'{c}:")), "zsh completion lacks {c}");
        assert!(
            fish.contains(&format!("-a \"{c}\"")),
            "fish completion lacks {c}"
        );
    }
}

#[test]
fn the_man_pages_render_with_groff_and_cover_every_command() {
    let page = travpro(&["man"]);
    assert!(page.contains(".TH travpro 1"), "{}", &page[..200]);
    let tmp = tempfile::tempdir().unwrap();
    let o = Command::new(env!("CARGO_BIN_EXE_travpro"))
        .args(["man", "--dir"])
        .arg(tmp.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    for c in subcommands() {
        let f = tmp.path().join(format!("travpro-{c}.1"));
        let roff = std::fs::read_to_string(&f).unwrap_or_else(|e| panic!("{}: {e}", f.display()));
        assert!(roff.contains(&format!(".TH travpro-{c} 1")), "{c}");
    }
    // groff (as `man` runs it: -k for UTF-8 input) reads every page without a warning; groff-base
    // comes with man-db (CI's machines have it); missing, the test fails
    {
        for e in std::fs::read_dir(tmp.path()).unwrap() {
            let f = e.unwrap().path();
            let o = Command::new("groff")
                .args(["-k", "-man", "-Tutf8", "-ww", "-z"])
                .arg(&f)
                .output()
                .unwrap();
            assert!(
                o.status.success() && o.stderr.is_empty(),
                "{}: {}",
                f.display(),
                String::from_utf8_lossy(&o.stderr)
            );
        }
    }
}

/// A number the guide states about the code, and the text it must appear in.
struct Claim {
    page: &'static str,
    text: String,
}

fn claims() -> Vec<Claim> {
    use travpro::model::adapt::AdaptOptions;
    use travpro::model::bounds::*;
    use travpro::pipeline::preprocess::{MAX_DECODE_BYTES, MAX_SIDE};
    let b = "reference/bounds.md";
    let a = AdaptOptions::default();
    let c = |page, text: String| Claim { page, text };
    #[allow(unused_mut)]
    let mut claims = vec![
        c(
            "embedding/browser.md",
            format!(
                "a zero or oversized frame (at most {} pixels a side)",
                travpro::ops::frame::MAX_SIDE
            ),
        ),
        c(b, format!("| hidden_size (config.json / packed metadata) | 1 ..= {MAX_HIDDEN} |")),
        c(b, format!("| num_hidden_layers | 1 ..= {MAX_LAYERS}, ")),
        c(b, format!("| num_attention_heads | 1 ..= {MAX_HEADS} ")),
        c(b, format!("| intermediate_size | 1 ..= {MAX_INTERMEDIATE} |")),
        c(b, format!("| patch_size | 1 ..= {MAX_PATCH} |")),
        c(b, format!("| num_register_tokens | 0 ..= {MAX_REGISTERS} |")),
        c(b, format!("| image_h, image_w (heads metadata) | patch_size ..= {MAX_IMAGE_SIDE}, ")),
        c(b, format!("| grid_h, grid_w (heads metadata) | 1 ..= {GRID_PER_PATCH} × the patch grid per side ")),
        c(b, format!("| C′ (proj.weight rows) | 1 ..= {MAX_PROJ} |")),
        c(b, format!("(adapter_config.json) | 1 ..= {MAX_LORA_RANK}; ")),
        c(b, format!("K 1 ..= {MAX_BANK_K}, C 1 ..= {MAX_TOKEN_C} |")),
        c(b, format!("C 1 ..= {MAX_TOKEN_C}, ≤ {MAX_NPY_DIMS} header dimensions")),
        c(
            b,
            format!(
                "(top level or a relation's) | 1 ..= {}; the pairs of every class pair of a spec together ≤ {} |",
                travpro::pipeline::annotations::spec::MAX_PER_CLASS_PAIR,
                travpro::pipeline::annotations::MAX_PAIRS
            ),
        ),
        c(
            b,
            format!(
                "| camera file grid (`--camera`) | rows × cols ≤ {} cells;",
                travpro::pipeline::bev::camera::MAX_CELLS
            ),
        ),
        c(
            "reliability.md",
            format!(
                "refuses images over {MAX_SIDE} pixels a\nside or {} GiB of pixels",
                MAX_DECODE_BYTES >> 30
            ),
        ),
        c(
            "workflows/adaptation.md",
            format!(
                "Defaults: β = {} (the default), lr = {} and {} full-batch steps",
                a.beta, a.lr, a.steps
            ),
        ),
        c(
            "workflows/teacher-maps.md",
            format!(
                "one chunk of `--chunk-tokens` tokens at a time (default {},",
                travpro::model::teacher::DEFAULT_CHUNK_TOKENS
            ),
        ),
    ];
    #[cfg(feature = "studio")]
    claims.extend(studio_defaults());
    claims
}

/// The studio chapter's defaults are those `travpro studio --help` prints (`[default: …]`).
#[cfg(feature = "studio")]
fn studio_defaults() -> Vec<Claim> {
    let help = travpro(&["studio", "--help"]);
    let default = |flag: &str| {
        help.lines()
            .find(|l| l.trim_start().starts_with(&format!("{flag} ")))
            .and_then(|l| l.split("[default: ").nth(1))
            .and_then(|r| r.split(']').next())
            .unwrap_or_else(|| panic!("travpro studio --help: no default for {flag}"))
            .to_string()
    };
    [
        ("--queue", "a queue of `--queue` jobs (default {})"),
        (
            "--header-timeout",
            "within `--header-timeout` seconds (default {})",
        ),
        (
            "--body-timeout",
            "within `--body-timeout` seconds (default {})",
        ),
        (
            "--max-connections",
            "at most `--max-connections` are open (default {})",
        ),
    ]
    .into_iter()
    .map(|(flag, text)| Claim {
        page: "workflows/studio.md",
        text: text.replace("{}", &default(flag)),
    })
    .collect()
}

#[test]
fn the_numbers_the_guide_states_match_the_code() {
    let mut wrong = Vec::new();
    for claim in claims() {
        let page = repo("docs/src").join(claim.page);
        let text = std::fs::read_to_string(&page).unwrap();
        // the guide wraps lines: compare with runs of whitespace folded to one space
        let fold = |s: &str| s.split_whitespace().collect::<Vec<_>>().join(" ");
        if !fold(&text).contains(&fold(&claim.text)) {
            wrong.push(format!("{}: {:?}", claim.page, claim.text));
        }
    }
    assert!(
        wrong.is_empty(),
        "the guide no longer states what the code does:\n{}",
        wrong.join("\n")
    );
}

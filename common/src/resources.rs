//! How much memory this process may still use, so that a configuration that cannot fit is
//! refused by name at start instead of aborting (or swapping) halfway through allocating.
//!
//! The budget is the smallest of: the kernel's `MemAvailable` (`/proc/meminfo`), the cgroup
//! v2 limit's headroom (`/sys/fs/cgroup/memory.max` − `memory.current`), and the address-space
//! limit's headroom (`ulimit -v`: `Max address space` in `/proc/self/limits` − `VmSize`).
//! Where none can be read (not Linux), nothing is refused.

use std::path::Path;

fn read(path: impl AsRef<Path>) -> Option<String> {
    std::fs::read_to_string(path).ok()
}

/// The value of `key:` in a `/proc` table, in bytes (the tables give kB).
fn proc_kb(text: &str, key: &str) -> Option<u64> {
    text.lines()
        .find_map(|l| l.strip_prefix(key)?.strip_prefix(':'))
        .and_then(|rest| rest.split_whitespace().next()?.parse::<u64>().ok())
        .map(|kb| kb.saturating_mul(1024))
}

fn cgroup_headroom() -> Option<u64> {
    let max = read("/sys/fs/cgroup/memory.max")?
        .trim()
        .parse::<u64>()
        .ok()?;
    let current = read("/sys/fs/cgroup/memory.current")
        .and_then(|t| t.trim().parse::<u64>().ok())
        .unwrap_or(0);
    Some(max.saturating_sub(current))
}

fn address_space_headroom() -> Option<u64> {
    let limits = read("/proc/self/limits")?;
    let soft = limits
        .lines()
        .find(|l| l.starts_with("Max address space"))?
        .split_whitespace()
        .nth(3)?
        .parse::<u64>()
        .ok()?;
    let size = read("/proc/self/status").and_then(|s| proc_kb(&s, "VmSize"))?;
    Some(soft.saturating_sub(size))
}

/// Bytes this process may still allocate, if the system says.
pub fn available_memory_bytes() -> Option<u64> {
    let meminfo = read("/proc/meminfo").and_then(|m| proc_kb(&m, "MemAvailable"));
    [meminfo, cgroup_headroom(), address_space_headroom()]
        .into_iter()
        .flatten()
        .min()
}

/// Refuses `need` bytes for `what` when they exceed 80 % of what is available.
pub fn check_memory(what: &dyn std::fmt::Display, need: u64) -> Result<(), String> {
    check_memory_within(what, need, available_memory_bytes())
}

/// [`check_memory`] against a given budget (`None`: unknown, nothing refused).
pub fn check_memory_within(
    what: &dyn std::fmt::Display,
    need: u64,
    available: Option<u64>,
) -> Result<(), String> {
    match available {
        Some(a) if need > a / 5 * 4 => Err(format!(
            "{what} needs about {:.2} GB of memory, and {:.2} GB is available (80 % of it may \
             be used): make it smaller",
            need as f64 / 1e9,
            a as f64 / 1e9
        )),
        _ => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn proc_tables_are_read_in_bytes() {
        let t = "MemTotal:       16318412 kB\nMemAvailable:   12000000 kB\n";
        assert_eq!(proc_kb(t, "MemAvailable"), Some(12_000_000 * 1024));
        assert_eq!(proc_kb(t, "Missing"), None);
    }

    #[test]
    fn budgets_refuse_by_name_and_unknown_budgets_refuse_nothing() {
        let e = check_memory_within(&"rollout.num_envs = 65536", 4_000_000_000, Some(3 << 30))
            .expect_err("too big");
        assert!(
            e.contains("rollout.num_envs = 65536") && e.contains("4.00 GB"),
            "{e}"
        );
        assert!(check_memory_within(&"x", 1 << 20, Some(3 << 30)).is_ok());
        assert!(check_memory_within(&"x", u64::MAX, None).is_ok());
        #[cfg(target_os = "linux")]
        assert!(available_memory_bytes().is_some_and(|a| a > 0));
    }
}

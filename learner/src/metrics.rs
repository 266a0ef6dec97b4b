//! Metrics: a long-format CSV (`step,wall_time,tag,value`) and TensorBoard event files, both
//! under the run folder, both appended to across resumes.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};

/// CRC-32C (Castagnoli), as TFRecord framing uses.
fn crc32c(data: &[u8]) -> u32 {
    static TABLE: std::sync::OnceLock<[u32; 256]> = std::sync::OnceLock::new();
    let t = TABLE.get_or_init(|| {
        let mut t = [0u32; 256];
        for (i, e) in t.iter_mut().enumerate() {
            let mut c = i as u32;
            for _ in 0..8 {
                c = if c & 1 != 0 {
                    0x82F6_3B78 ^ (c >> 1)
                } else {
                    c >> 1
                };
            }
            *e = c;
        }
        t
    });
    let mut c = !0u32;
    for &b in data {
        c = t[((c ^ u32::from(b)) & 0xff) as usize] ^ (c >> 8);
    }
    !c
}

fn masked_crc(data: &[u8]) -> u32 {
    let c = crc32c(data);
    (c.rotate_right(15)).wrapping_add(0xa282_ead8)
}

fn varint(mut v: u64, out: &mut Vec<u8>) {
    while v >= 0x80 {
        out.push((v as u8) | 0x80);
        v >>= 7;
    }
    out.push(v as u8);
}

fn len_field(tag: u8, bytes: &[u8], out: &mut Vec<u8>) {
    out.push(tag);
    varint(bytes.len() as u64, out);
    out.extend_from_slice(bytes);
}

/// An `Event` protobuf: wall_time (1, double), step (2, int64), and either file_version
/// (3, string) or a summary (5) with one simple_value.
fn event(
    wall_time: f64,
    step: i64,
    file_version: Option<&str>,
    scalar: Option<(&str, f32)>,
) -> Vec<u8> {
    let mut e = Vec::new();
    e.push(0x09);
    e.extend_from_slice(&wall_time.to_le_bytes());
    e.push(0x10);
    varint(step as u64, &mut e);
    if let Some(v) = file_version {
        len_field(0x1a, v.as_bytes(), &mut e);
    }
    if let Some((tag, value)) = scalar {
        let mut val = Vec::new();
        len_field(0x0a, tag.as_bytes(), &mut val);
        val.push(0x15);
        val.extend_from_slice(&value.to_le_bytes());
        let mut summary = Vec::new();
        len_field(0x0a, &val, &mut summary);
        len_field(0x2a, &summary, &mut e);
    }
    e
}

fn now() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

/// TensorBoard event-file writer (TFRecord framing).
#[derive(Debug)]
pub struct EventWriter {
    out: BufWriter<File>,
    path: PathBuf,
}

impl EventWriter {
    /// Creates a new `events.out.tfevents.<time>.<host>` file in `dir`.
    pub fn create(dir: &Path) -> std::io::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let host = std::env::var("HOSTNAME").unwrap_or_else(|_| "roverfly".to_owned());
        let t = now();
        let path = dir.join(format!(
            "events.out.tfevents.{}.{}.{}",
            t as u64,
            host,
            std::process::id()
        ));
        let mut w = Self {
            out: BufWriter::new(File::create(&path)?),
            path,
        };
        w.record(&event(t, 0, Some("brain.Event:2"), None))?;
        Ok(w)
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn record(&mut self, data: &[u8]) -> std::io::Result<()> {
        let len = (data.len() as u64).to_le_bytes();
        self.out.write_all(&len)?;
        self.out.write_all(&masked_crc(&len).to_le_bytes())?;
        self.out.write_all(data)?;
        self.out.write_all(&masked_crc(data).to_le_bytes())
    }

    /// One scalar.
    pub fn scalar(&mut self, tag: &str, value: f64, step: u64) -> std::io::Result<()> {
        self.record(&event(now(), step as i64, None, Some((tag, value as f32))))
    }

    /// A `SessionLog { status: START }` event at `step` (Event field 6): TensorBoard drops
    /// the events of earlier files with a later step (a restart's orphaned data).
    pub fn session_start(&mut self, step: u64) -> std::io::Result<()> {
        let mut e = event(now(), step as i64, None, None);
        e.extend_from_slice(&[0x32, 0x02, 0x08, 0x01]);
        self.record(&e)
    }

    /// Flushes to disk.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.out.flush()
    }
}

/// Both sinks.
#[derive(Debug)]
pub struct Metrics {
    csv: BufWriter<File>,
    tb: EventWriter,
}

impl Metrics {
    /// Opens `metrics.csv` (appending, header written when new) and a new event file in
    /// `run_dir`.
    pub fn open(run_dir: &Path) -> std::io::Result<Self> {
        Self::open_at(run_dir, None).map(|(m, _)| m)
    }

    /// Opens a run's metrics to continue from env step `resume` (a resumed run): rows of
    /// metrics.csv after that step (written by updates after the checkpoint, which the resumed
    /// run redoes) are removed first, atomically, and the new event file starts with a
    /// TensorBoard `SessionLog.START` at that step, which makes TensorBoard discard the old
    /// files' later events. Returns the metrics and the number of rows removed.
    pub fn open_at(run_dir: &Path, resume: Option<u64>) -> std::io::Result<(Self, usize)> {
        let path = run_dir.join("metrics.csv");
        let mut removed = 0;
        if let (Some(step), true) = (resume, path.exists()) {
            let text = std::fs::read_to_string(&path)?;
            let mut kept = String::with_capacity(text.len());
            for (i, line) in text.lines().enumerate() {
                // A row cut short by a crash has fewer than four fields: removed too.
                let row_step = (line.split(',').count() == 4)
                    .then(|| line.split(',').next().and_then(|f| f.parse::<u64>().ok()))
                    .flatten();
                if i == 0 || row_step.is_some_and(|s| s <= step) {
                    kept.push_str(line);
                    kept.push('\n');
                } else {
                    removed += 1;
                }
            }
            if removed > 0 || !text.ends_with('\n') {
                let tmp = run_dir.join("metrics.csv.tmp");
                std::fs::write(&tmp, kept)?;
                std::fs::rename(&tmp, &path)?;
            }
        }
        let fresh = !path.exists();
        let mut csv = BufWriter::new(OpenOptions::new().create(true).append(true).open(&path)?);
        if fresh {
            writeln!(csv, "step,wall_time,tag,value")?;
        }
        let mut tb = EventWriter::create(run_dir)?;
        if let Some(step) = resume {
            tb.session_start(step)?;
        }
        Ok((Self { csv, tb }, removed))
    }

    /// Records `tag` = `value` at env step `step` (non-finite values are skipped).
    pub fn scalar(&mut self, tag: &str, value: f64, step: u64) -> std::io::Result<()> {
        if !value.is_finite() {
            return Ok(());
        }
        writeln!(self.csv, "{step},{:.3},{tag},{value}", now())?;
        self.tb.scalar(tag, value, step)
    }

    /// Flushes both.
    pub fn flush(&mut self) -> std::io::Result<()> {
        self.csv.flush()?;
        self.tb.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_resume_removes_the_rows_after_its_checkpoint_and_cut_rows() {
        let dir = std::env::temp_dir().join(format!("roverfly-metrics-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).expect("dir");
        let path = dir.join("metrics.csv");
        std::fs::write(
            &path,
            "step,wall_time,tag,value\n10,1.0,a,1\n20,2.0,a,2\n30,3.0,a,3\n40,4.0,a",
        )
        .expect("write");
        let (mut m, removed) = Metrics::open_at(&dir, Some(20)).expect("open");
        assert_eq!(removed, 2);
        m.scalar("a", 3.5, 30).expect("scalar");
        m.flush().expect("flush");
        let text = std::fs::read_to_string(&path).expect("read");
        let steps: Vec<&str> = text
            .lines()
            .skip(1)
            .filter_map(|l| l.split(',').next())
            .collect();
        assert_eq!(steps, ["10", "20", "30"], "{text}");
        // A fresh run and a resume with nothing to remove leave the file alone.
        let (_, removed) = Metrics::open_at(&dir, Some(30)).expect("open");
        assert_eq!(removed, 0);
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn crc32c_matches_the_standard_check_value() {
        // The CRC-32C check value of "123456789".
        assert_eq!(crc32c(b"123456789"), 0xE306_9283);
    }

    #[test]
    fn event_encoding_matches_a_hand_encoding() {
        let e = event(1.0, 5, None, Some(("a", 2.0)));
        let mut want = vec![0x09];
        want.extend_from_slice(&1.0f64.to_le_bytes());
        // Event.summary (5) = Summary { value (1) = Value { tag (1) = "a", simple_value (2) } }.
        want.extend_from_slice(&[0x10, 5, 0x2a, 10, 0x0a, 8, 0x0a, 1, b'a', 0x15]);
        want.extend_from_slice(&2.0f32.to_le_bytes());
        assert_eq!(e, want);
    }
}

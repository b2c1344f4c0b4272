//! Run logging: TensorBoard event files, a JSON-lines metrics log and a progress display.
//!
//! Everything here is written so that a run killed at any moment keeps what it logged up to its
//! last completed call: event records and metric lines reach the operating system as soon as
//! they are written, never waiting in a buffer for a clean shutdown.

use std::fs::{self, File, OpenOptions};
use std::io::{self, BufWriter, ErrorKind, IsTerminal, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use anyhow::{bail, ensure, Context, Result};
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// Writes scalar summaries as a TensorBoard event file, so `tensorboard --logdir <run dir>` can
/// plot a run while it trains, with no Python on the training side.
///
/// An event file is a TFRecord stream of serialized `tensorflow.Event` protobufs. Scalars need
/// only a handful of protobuf fields, so they are encoded by hand (module `proto` below) rather
/// than through a protobuf code generator.
pub struct EventWriter {
    out: BufWriter<File>,
    path: PathBuf,
}

impl EventWriter {
    /// Creates `dir` if needed and a new `events.out.tfevents.<unix_secs>.<hostname>.sdvt` in it,
    /// starting with the `brain.Event:2` version record TensorBoard expects first.
    ///
    /// An existing file is never overwritten: a writer started within the same second in the
    /// same directory (a quick resume) gets a `.1`, `.2`, ... suffix, which TensorBoard still
    /// reads since it only looks for `tfevents` in the name.
    pub fn create(dir: &Path) -> Result<Self> {
        fs::create_dir_all(dir).with_context(|| format!("creating log directory {}", dir.display()))?;
        let secs = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
        let (file, path) = create_new_file(dir, &format!("events.out.tfevents.{secs}.{}.sdvt", hostname()))?;
        let mut writer = Self { out: BufWriter::new(file), path };
        writer.write_event(&proto::file_version_event(wall_time(), "brain.Event:2"))?;
        writer.flush()?;
        Ok(writer)
    }

    /// The event file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Logs one scalar and flushes it.
    pub fn scalar(&mut self, tag: &str, step: i64, value: f64) -> Result<()> {
        self.scalars(step, &[(tag, value)])
    }

    /// Logs several scalars of one step as a single event and flushes it. Values are stored as
    /// `f32`, the type of TensorBoard's `simple_value`.
    pub fn scalars(&mut self, step: i64, values: &[(&str, f64)]) -> Result<()> {
        if values.is_empty() {
            return Ok(());
        }
        self.write_event(&proto::scalar_event(wall_time(), step, values))?;
        self.flush()
    }

    /// Hands everything written so far to the operating system.
    pub fn flush(&mut self) -> Result<()> {
        self.out.flush().with_context(|| format!("flushing {}", self.path.display()))
    }

    fn write_event(&mut self, event: &[u8]) -> Result<()> {
        write_record(&mut self.out, event).with_context(|| format!("writing {}", self.path.display()))
    }
}

/// Reads every scalar of an event file as `(step, tag, value)`, in file order.
///
/// Both checksums of every record are verified and a truncated last record is an error, so a
/// test that round-trips through this reader also checks the framing TensorBoard relies on.
pub fn read_event_scalars(path: &Path) -> Result<Vec<(i64, String, f32)>> {
    let bytes = fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    let mut rest = bytes.as_slice();
    let mut scalars = Vec::new();
    while !rest.is_empty() {
        let offset = bytes.len() - rest.len();
        let event = take_record(&mut rest).with_context(|| format!("{}: record at byte {offset}", path.display()))?;
        scalars.extend(
            proto::decode_scalars(event).with_context(|| format!("{}: event at byte {offset}", path.display()))?,
        );
    }
    Ok(scalars)
}

fn wall_time() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs_f64()).unwrap_or(0.0)
}

/// The host name for event file names, reduced to characters that are safe in a file name.
fn hostname() -> String {
    let raw = fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .unwrap_or_default();
    let clean: String =
        raw.trim().chars().filter(|c| c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.')).collect();
    if clean.is_empty() {
        "localhost".to_owned()
    } else {
        clean
    }
}

fn create_new_file(dir: &Path, name: &str) -> Result<(File, PathBuf)> {
    for n in 0..100 {
        let path = if n == 0 { dir.join(name) } else { dir.join(format!("{name}.{n}")) };
        match OpenOptions::new().write(true).create_new(true).open(&path) {
            Ok(file) => return Ok((file, path)),
            Err(e) if e.kind() == ErrorKind::AlreadyExists => continue,
            Err(e) => return Err(e).with_context(|| format!("creating {}", path.display())),
        }
    }
    bail!("{}: too many event files named {name}.*", dir.display())
}

/// The checksum TFRecord stores: CRC-32C, rotated and offset so that a CRC computed over data
/// that itself contains CRCs does not degenerate.
fn masked_crc(bytes: &[u8]) -> u32 {
    let crc = crc32c::crc32c(bytes);
    crc.rotate_right(15).wrapping_add(0xa282_ead8)
}

/// TFRecord framing: u64 LE length, masked CRC of those 8 bytes, the data, masked CRC of the data.
fn write_record(out: &mut impl Write, data: &[u8]) -> io::Result<()> {
    let len = (data.len() as u64).to_le_bytes();
    out.write_all(&len)?;
    out.write_all(&masked_crc(&len).to_le_bytes())?;
    out.write_all(data)?;
    out.write_all(&masked_crc(data).to_le_bytes())
}

/// Splits the first TFRecord off `rest`, checking both of its CRCs, and returns its data.
fn take_record<'a>(rest: &mut &'a [u8]) -> Result<&'a [u8]> {
    let (header, tail) = split(rest, 12).context("truncated record header")?;
    let (len_bytes, len_crc) = header.split_at(8);
    ensure!(masked_crc(len_bytes).to_le_bytes() == len_crc, "length checksum mismatch");
    let len = usize::try_from(u64::from_le_bytes(len_bytes.try_into()?)).context("record length overflows")?;
    let (data, tail) = split(tail, len).context("truncated record data")?;
    let (data_crc, tail) = split(tail, 4).context("truncated record data checksum")?;
    ensure!(masked_crc(data).to_le_bytes() == data_crc, "data checksum mismatch");
    *rest = tail;
    Ok(data)
}

fn split(bytes: &[u8], n: usize) -> Option<(&[u8], &[u8])> {
    (bytes.len() >= n).then(|| bytes.split_at(n))
}

/// Hand-written protobuf encoding of the few `tensorflow.Event` fields scalars need:
/// `Event { double wall_time = 1; int64 step = 2; string file_version = 3; Summary summary = 5; }`,
/// `Summary { repeated Value value = 1; }`, `Summary.Value { string tag = 1; float simple_value = 2; }`.
mod proto {
    use anyhow::{bail, ensure, Context, Result};

    const VARINT: u8 = 0;
    const FIXED64: u8 = 1;
    const LEN: u8 = 2;
    const FIXED32: u8 = 5;

    pub(super) fn file_version_event(wall_time: f64, version: &str) -> Vec<u8> {
        let mut event = event_header(wall_time, 0);
        len_field(&mut event, 3, version.as_bytes());
        event
    }

    pub(super) fn scalar_event(wall_time: f64, step: i64, values: &[(&str, f64)]) -> Vec<u8> {
        let mut summary = Vec::new();
        for &(tag, value) in values {
            let mut entry = Vec::new();
            len_field(&mut entry, 1, tag.as_bytes());
            key(&mut entry, 2, FIXED32);
            entry.extend_from_slice(&(value as f32).to_le_bytes());
            len_field(&mut summary, 1, &entry);
        }
        let mut event = event_header(wall_time, step);
        len_field(&mut event, 5, &summary);
        event
    }

    fn event_header(wall_time: f64, step: i64) -> Vec<u8> {
        let mut event = Vec::new();
        key(&mut event, 1, FIXED64);
        event.extend_from_slice(&wall_time.to_le_bytes());
        key(&mut event, 2, VARINT);
        // int64 is a varint of the two's-complement bits, so negative steps take 10 bytes.
        varint(&mut event, step as u64);
        event
    }

    fn key(out: &mut Vec<u8>, field: u32, wire_type: u8) {
        varint(out, u64::from(field << 3 | u32::from(wire_type)));
    }

    fn len_field(out: &mut Vec<u8>, field: u32, bytes: &[u8]) {
        key(out, field, LEN);
        varint(out, bytes.len() as u64);
        out.extend_from_slice(bytes);
    }

    fn varint(out: &mut Vec<u8>, mut value: u64) {
        while value >= 0x80 {
            out.push((value & 0x7f) as u8 | 0x80);
            value >>= 7;
        }
        out.push(value as u8);
    }

    enum Value<'a> {
        Varint(u64),
        Fixed64,
        Bytes(&'a [u8]),
        Fixed32([u8; 4]),
    }

    /// A cursor over one message's fields; fields of other kinds are skipped, as protobuf
    /// readers must, so events with images or histograms still decode.
    struct Fields<'a>(&'a [u8]);

    impl<'a> Fields<'a> {
        fn next_field(&mut self) -> Result<Option<(u64, Value<'a>)>> {
            if self.0.is_empty() {
                return Ok(None);
            }
            let key = self.varint()?;
            let value = match (key & 7) as u8 {
                VARINT => Value::Varint(self.varint()?),
                FIXED64 => {
                    self.take(8)?;
                    Value::Fixed64
                }
                LEN => {
                    let len = usize::try_from(self.varint()?).context("field length overflows")?;
                    Value::Bytes(self.take(len)?)
                }
                FIXED32 => Value::Fixed32(self.take(4)?.try_into()?),
                other => bail!("unsupported protobuf wire type {other}"),
            };
            Ok(Some((key >> 3, value)))
        }

        fn varint(&mut self) -> Result<u64> {
            let mut value = 0u64;
            for shift in (0..70).step_by(7) {
                let (&byte, rest) = self.0.split_first().context("truncated varint")?;
                self.0 = rest;
                value |= u64::from(byte & 0x7f) << shift;
                if byte & 0x80 == 0 {
                    return Ok(value);
                }
            }
            bail!("varint longer than 10 bytes")
        }

        fn take(&mut self, n: usize) -> Result<&'a [u8]> {
            ensure!(self.0.len() >= n, "truncated protobuf field");
            let (head, rest) = self.0.split_at(n);
            self.0 = rest;
            Ok(head)
        }
    }

    /// The `(step, tag, simple_value)` of each scalar in an encoded `Event`; the file-version
    /// event has none. The step is applied after the whole event is read since protobuf allows
    /// fields in any order.
    pub(super) fn decode_scalars(event: &[u8]) -> Result<Vec<(i64, String, f32)>> {
        let mut step = 0;
        let mut scalars = Vec::new();
        let mut fields = Fields(event);
        while let Some((field, value)) = fields.next_field()? {
            match (field, value) {
                (2, Value::Varint(v)) => step = v as i64,
                (5, Value::Bytes(summary)) => decode_summary(summary, &mut scalars)?,
                _ => {}
            }
        }
        Ok(scalars.into_iter().map(|(tag, value)| (step, tag, value)).collect())
    }

    fn decode_summary(summary: &[u8], scalars: &mut Vec<(String, f32)>) -> Result<()> {
        let mut fields = Fields(summary);
        while let Some((field, value)) = fields.next_field()? {
            let (1, Value::Bytes(entry)) = (field, value) else { continue };
            let mut tag = String::new();
            let mut simple_value = None;
            let mut entry_fields = Fields(entry);
            while let Some((field, value)) = entry_fields.next_field()? {
                match (field, value) {
                    (1, Value::Bytes(bytes)) => tag = String::from_utf8(bytes.to_vec()).context("tag is not UTF-8")?,
                    (2, Value::Fixed32(bytes)) => simple_value = Some(f32::from_le_bytes(bytes)),
                    _ => {}
                }
            }
            if let Some(value) = simple_value {
                scalars.push((tag, value));
            }
        }
        Ok(())
    }
}

/// Appends one JSON object per line to `metrics.jsonl`: easy to grep, to load with pandas
/// (`read_json(path, lines=True)`) and to keep appending to when a run resumes.
pub struct MetricsLog {
    file: File,
    path: PathBuf,
}

impl MetricsLog {
    /// The log's file name inside the run directory.
    pub const FILE_NAME: &'static str = "metrics.jsonl";

    /// Opens `dir/metrics.jsonl` for appending, creating `dir` and the file if needed.
    ///
    /// If a killed run left a partial last line, a newline is added first so that new records
    /// stay parseable; the partial record itself is lost either way.
    pub fn open(dir: &Path) -> Result<Self> {
        fs::create_dir_all(dir).with_context(|| format!("creating log directory {}", dir.display()))?;
        let path = dir.join(Self::FILE_NAME);
        let context = || format!("opening {}", path.display());
        let mut file = OpenOptions::new().read(true).append(true).create(true).open(&path).with_context(context)?;
        let len = file.metadata().with_context(context)?.len();
        if len > 0 {
            let mut last = [0u8];
            file.seek(SeekFrom::Start(len - 1)).and_then(|_| file.read_exact(&mut last)).with_context(context)?;
            if last != *b"\n" {
                file.write_all(b"\n").with_context(context)?;
            }
        }
        Ok(Self { file, path })
    }

    /// The file being appended to.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Drops the records of iterations after `iteration`: a run killed after logging an
    /// iteration but before checkpointing it repeats that iteration when resumed, and its log
    /// must hold each iteration once. The file is rewritten atomically (temporary file, rename).
    pub fn forget_after(&mut self, iteration: u64) -> Result<()> {
        let context = || format!("rewriting {}", self.path.display());
        let text = fs::read_to_string(&self.path).with_context(context)?;
        let kept: String = text
            .lines()
            .filter(|line| {
                let logged = serde_json::from_str::<serde_json::Value>(line).ok().and_then(|r| r["iteration"].as_u64());
                logged.is_some_and(|i| i <= iteration)
            })
            .flat_map(|line| [line, "\n"])
            .collect();
        if kept.len() == text.len() {
            return Ok(());
        }
        let tmp = self.path.with_extension("jsonl.tmp");
        fs::write(&tmp, kept).and_then(|()| fs::rename(&tmp, &self.path)).with_context(context)?;
        *self = Self::open(self.path.parent().unwrap_or(Path::new(".")))?;
        Ok(())
    }

    /// Appends `record`, which must be a JSON object, as one line. The line goes out in a
    /// single unbuffered write, so a crash cannot leave half of it behind in a buffer.
    pub fn append(&mut self, record: &serde_json::Value) -> Result<()> {
        ensure!(record.is_object(), "a metrics record must be a JSON object, got {record}");
        let mut line = serde_json::to_vec(record)?;
        line.push(b'\n');
        self.file
            .write_all(&line)
            .and_then(|()| self.file.flush())
            .with_context(|| format!("writing {}", self.path.display()))
    }
}

/// How often a [`Progress`] prints a plain summary line when stderr is not a terminal (CI logs,
/// `nohup`, a job scheduler's log file): often enough to see a run is alive, rarely enough not
/// to flood the log.
pub const PLAIN_SUMMARY_INTERVAL: Duration = Duration::from_secs(10);

/// Progress of a training run or an evaluation loop on stderr: a live bar on a terminal, a
/// summary line every [`PLAIN_SUMMARY_INTERVAL`] otherwise, nothing when disabled.
///
/// Rate and ETA count only the work done since this `Progress` was made, so a resumed run
/// does not claim the frames of its checkpoint as its own speed.
pub struct Progress {
    label: String,
    total: u64,
    start: u64,
    started: Instant,
    done: AtomicU64,
    /// The latest recent-return / recent-success text, kept for the final summary.
    extras: Mutex<String>,
    output: Output,
}

enum Output {
    Bar(ProgressBar),
    Plain { last_print: Mutex<Instant> },
    Silent,
}

impl Progress {
    /// Progress of a training run of `total_frames` environment frames, resuming at
    /// `start_frames`. With `enabled` false nothing is ever printed.
    pub fn new(total_frames: u64, start_frames: u64, enabled: bool) -> Self {
        Self::build("frames", total_frames, start_frames, enabled)
    }

    /// A counter of `total` items (evaluation episodes, tasks), advanced with [`Progress::inc`].
    pub fn counter(total: u64, label: &str) -> Self {
        Self::build(label, total, 0, true)
    }

    fn build(label: &str, total: u64, start: u64, enabled: bool) -> Self {
        let output = if !enabled {
            Output::Silent
        } else if io::stderr().is_terminal() {
            let bar = ProgressBar::with_draw_target(Some(total), ProgressDrawTarget::stderr());
            bar.set_style(ProgressStyle::with_template("{bar:30.cyan/blue} {msg}").expect("valid progress template"));
            bar.set_position(start);
            Output::Bar(bar)
        } else {
            Output::Plain { last_print: Mutex::new(Instant::now()) }
        };
        let progress = Self {
            label: label.to_owned(),
            total,
            start,
            started: Instant::now(),
            done: AtomicU64::new(start),
            extras: Mutex::new(String::new()),
            output,
        };
        progress.refresh(false);
        progress
    }

    /// Reports that `frames` frames are done, with the recent mean return and success rate when
    /// known.
    pub fn update(&self, frames: u64, recent_return: Option<f64>, recent_success: Option<f64>) {
        self.done.store(frames, Ordering::Relaxed);
        let mut extras = String::new();
        if let Some(r) = recent_return {
            extras.push_str(&format!(" | return {r:.3}"));
        }
        if let Some(s) = recent_success {
            extras.push_str(&format!(" | success {s:.3}"));
        }
        *self.extras.lock().unwrap_or_else(|e| e.into_inner()) = extras;
        self.refresh(false);
    }

    /// Advances a counter by `n` items.
    pub fn inc(&self, n: u64) {
        self.done.fetch_add(n, Ordering::Relaxed);
        self.refresh(false);
    }

    /// Ends the display: leaves the bar on screen, or prints a last summary line.
    pub fn finish(&self) {
        self.refresh(true);
        if let Output::Bar(bar) = &self.output {
            bar.finish();
        }
    }

    fn refresh(&self, force_plain: bool) {
        let done = self.done.load(Ordering::Relaxed);
        let line = || {
            let extras = self.extras.lock().unwrap_or_else(|e| e.into_inner());
            status_line(&self.label, done, self.total, self.start, self.started.elapsed(), &extras)
        };
        match &self.output {
            Output::Bar(bar) => {
                bar.set_position(done);
                bar.set_message(line());
            }
            Output::Plain { last_print } => {
                let mut last_print = last_print.lock().unwrap_or_else(|e| e.into_inner());
                if force_plain || last_print.elapsed() >= PLAIN_SUMMARY_INTERVAL {
                    *last_print = Instant::now();
                    eprintln!("{}", line());
                }
            }
            Output::Silent => {}
        }
    }
}

/// `frames 1.20M/10.0M (12%) | 3.40k/s | elapsed 0:05:12 | ETA 0:41:00` followed by `extras`.
fn status_line(label: &str, done: u64, total: u64, start: u64, elapsed: Duration, extras: &str) -> String {
    let secs = elapsed.as_secs_f64();
    let rate = if secs > 0.0 { done.saturating_sub(start) as f64 / secs } else { 0.0 };
    let percent = if total > 0 { 100.0 * done as f64 / total as f64 } else { 100.0 };
    let eta = if done >= total {
        clock(Duration::ZERO)
    } else if rate > 0.0 {
        clock(Duration::from_secs_f64((total - done) as f64 / rate))
    } else {
        "?".to_owned()
    };
    format!(
        "{label} {}/{} ({percent:.0}%) | {}/s | elapsed {} | ETA {eta}{extras}",
        human(done as f64),
        human(total as f64),
        human(rate),
        clock(elapsed)
    )
}

/// A count with a k/M/G suffix above a thousand; exact below.
fn human(x: f64) -> String {
    match x {
        x if x >= 1e9 => format!("{:.2}G", x / 1e9),
        x if x >= 1e6 => format!("{:.2}M", x / 1e6),
        x if x >= 1e3 => format!("{:.2}k", x / 1e3),
        x if x.fract() == 0.0 => format!("{x:.0}"),
        x => format!("{x:.1}"),
    }
}

/// `h:mm:ss`.
fn clock(d: Duration) -> String {
    let s = d.as_secs();
    format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn event_scalars_round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let mut writer = EventWriter::create(dir.path()).unwrap();
        let name = writer.path().file_name().unwrap().to_str().unwrap().to_owned();
        assert!(name.starts_with("events.out.tfevents.") && name.ends_with(".sdvt"), "{name}");
        writer.scalar("train/return", 0, 1.5).unwrap();
        writer.scalars(2048, &[("train/success", 0.25), ("vae/loss", -3.75)]).unwrap();
        writer.scalar("big/step", 1 << 40, 1e6).unwrap();
        writer.scalar("negative/step", -7, 0.0).unwrap();
        writer.scalars(9, &[]).unwrap();

        // Read while the writer is still open: everything logged must already be on disk.
        let scalars = read_event_scalars(writer.path()).unwrap();
        let expected = [
            (0, "train/return", 1.5f32),
            (2048, "train/success", 0.25),
            (2048, "vae/loss", -3.75),
            (1 << 40, "big/step", 1e6),
            (-7, "negative/step", 0.0),
        ];
        assert_eq!(scalars.len(), expected.len());
        for ((step, tag, value), (want_step, want_tag, want_value)) in scalars.iter().zip(expected) {
            assert_eq!((*step, tag.as_str(), *value), (want_step, want_tag, want_value));
        }
    }

    #[test]
    fn first_record_is_the_file_version() {
        let dir = tempfile::tempdir().unwrap();
        let writer = EventWriter::create(dir.path()).unwrap();
        let bytes = fs::read(writer.path()).unwrap();
        let mut rest = bytes.as_slice();
        let event = take_record(&mut rest).unwrap();
        assert!(rest.is_empty());
        assert!(event.windows(13).any(|w| w == b"brain.Event:2"));
        assert!(read_event_scalars(writer.path()).unwrap().is_empty());
    }

    #[test]
    fn encoding_matches_protobuf_wire_format() {
        // Built by hand from the wire-format rules: key = field << 3 | wire type.
        let event = proto::scalar_event(0.5, 300, &[("a", 1.0)]);
        let mut want = vec![0x09];
        want.extend_from_slice(&0.5f64.to_le_bytes());
        want.extend_from_slice(&[0x10, 0xac, 0x02]); // step 300 as a varint
        want.extend_from_slice(&[0x2a, 0x0a, 0x0a, 0x08, 0x0a, 0x01, b'a', 0x15]);
        want.extend_from_slice(&1.0f32.to_le_bytes());
        assert_eq!(event, want);
    }

    #[test]
    fn known_masked_crc() {
        // 0xe3069283 is the standard CRC-32C check value of "123456789"; the masked value was
        // computed separately from the TFRecord masking formula.
        assert_eq!(crc32c::crc32c(b"123456789"), 0xe306_9283);
        assert_eq!(masked_crc(b"123456789"), 0xc78a_b0e5);
    }

    #[test]
    fn corruption_is_detected() {
        let dir = tempfile::tempdir().unwrap();
        let mut writer = EventWriter::create(dir.path()).unwrap();
        writer.scalar("loss", 1, 0.5).unwrap();
        let good = fs::read(writer.path()).unwrap();
        let corrupt_path = dir.path().join("corrupt");
        // Flip one bit in each position: length, its CRC, the data, the data CRC, in both records.
        for i in 0..good.len() {
            let mut bad = good.clone();
            bad[i] ^= 0x10;
            fs::write(&corrupt_path, &bad).unwrap();
            assert!(read_event_scalars(&corrupt_path).is_err(), "flipped byte {i} went unnoticed");
        }
        fs::write(&corrupt_path, &good[..good.len() - 1]).unwrap();
        let err = read_event_scalars(&corrupt_path).unwrap_err();
        assert!(format!("{err:#}").contains("truncated"), "{err:#}");
    }

    #[test]
    fn writers_in_one_second_get_distinct_files() {
        let dir = tempfile::tempdir().unwrap();
        let a = EventWriter::create(dir.path()).unwrap();
        let b = EventWriter::create(dir.path()).unwrap();
        assert_ne!(a.path(), b.path());
    }

    #[test]
    fn metrics_log_appends_and_resumes() {
        let dir = tempfile::tempdir().unwrap();
        let mut log = MetricsLog::open(dir.path()).unwrap();
        log.append(&json!({"frames": 100, "return": 1.5})).unwrap();
        assert!(log.append(&json!([1, 2])).is_err());
        drop(log);
        // A run killed mid-line leaves a partial record behind.
        let path = dir.path().join(MetricsLog::FILE_NAME);
        OpenOptions::new().append(true).open(&path).unwrap().write_all(b"{\"frames\": 2").unwrap();
        let mut log = MetricsLog::open(dir.path()).unwrap();
        log.append(&json!({"frames": 200})).unwrap();

        let text = fs::read_to_string(&path).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines.len(), 3);
        assert_eq!(serde_json::from_str::<serde_json::Value>(lines[0]).unwrap(), json!({"frames": 100, "return": 1.5}));
        assert!(serde_json::from_str::<serde_json::Value>(lines[1]).is_err());
        assert_eq!(serde_json::from_str::<serde_json::Value>(lines[2]).unwrap(), json!({"frames": 200}));
        assert!(text.ends_with('\n'));
    }

    #[test]
    fn a_resumed_log_forgets_the_iterations_after_its_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let mut log = MetricsLog::open(dir.path()).unwrap();
        for i in 1..=4u64 {
            log.append(&json!({"iteration": i})).unwrap();
        }
        let path = dir.path().join(MetricsLog::FILE_NAME);
        OpenOptions::new().append(true).open(&path).unwrap().write_all(b"{\"iteration\": 5").unwrap();
        let mut log = MetricsLog::open(dir.path()).unwrap();
        log.forget_after(3).unwrap();
        log.append(&json!({"iteration": 4})).unwrap();
        let logged: Vec<u64> = fs::read_to_string(&path)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["iteration"].as_u64().unwrap())
            .collect();
        assert_eq!(logged, [1, 2, 3, 4]);
        log.forget_after(4).unwrap();
        assert_eq!(fs::read_to_string(&path).unwrap().lines().count(), 4, "nothing after 4: nothing dropped");
    }

    #[test]
    fn status_line_reports_rate_and_eta_since_resume() {
        let line = status_line("frames", 3_000_000, 10_000_000, 1_000_000, Duration::from_secs(100), " | return 2.000");
        assert_eq!(line, "frames 3.00M/10.00M (30%) | 20.00k/s | elapsed 0:01:40 | ETA 0:05:50 | return 2.000");
        assert!(status_line("episodes", 0, 10, 0, Duration::ZERO, "").contains("ETA ?"));
        assert!(status_line("episodes", 10, 10, 0, Duration::from_secs(3), "").contains("(100%) | 3.3/s"));
    }

    #[test]
    fn disabled_progress_tracks_without_output() {
        let progress = Progress::new(1000, 200, false);
        progress.update(500, Some(1.0), None);
        assert_eq!(progress.done.load(Ordering::Relaxed), 500);
        assert!(progress.extras.lock().unwrap().contains("return 1.000"));
        progress.finish();

        let counter = Progress::counter(3, "episodes");
        counter.inc(1);
        counter.inc(2);
        assert_eq!(counter.done.load(Ordering::Relaxed), 3);
        counter.finish();
    }
}

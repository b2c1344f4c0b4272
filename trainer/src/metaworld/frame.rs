//! The frame protocol between a [`super::MetaWorldPool`] and its worker processes, over each
//! worker's stdin and stdout. Requests and answers are the same frame: `u8 tag`, `u32 len`
//! (little endian), `len` payload bytes. A request's tag is its [`Op`], an answer's its
//! [`Status`]; the Python worker (`trainer/python/sdvt_metaworld_worker.py`) holds the same two
//! tables, and `worker.rs`'s test compares them.
//!
//! Payloads, little endian (`u32` indices, `f32` floats):
//! * `INIT`: `u32 n`, n bytes of JSON (benchmark, seed, slots, reward version, cache), then the
//!   pickled task lists, empty for the first worker. Answer: `u32 n`, n bytes of JSON (task
//!   names, dims, versions), then the task lists if this worker built them.
//! * `SET_TASK`: `u32 slot`, `u32 task`, `u32 variant`. Answer: empty.
//! * `RESET`: `u32 slot`. Answer: the slot's observation.
//! * `STEP`: the clipped actions of all the worker's slots. Answer: `[n x obs][n rewards][n
//!   success]`, success as 0.0 or 1.0.
//! * `CRASH`: the worker raises (a test hook). Answer: status `RAISED`.
//!
//! On status `RAISED` the payload is the Python traceback as UTF-8.

use std::io::{self, Read, Write};

/// What a request asks of a worker.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Op {
    Init = 0,
    SetTask = 1,
    Reset = 2,
    Step = 3,
    Crash = 9,
}

impl Op {
    pub const ALL: [Op; 5] = [Op::Init, Op::SetTask, Op::Reset, Op::Step, Op::Crash];

    /// The member name in the Python worker's `Op` enum.
    pub fn python_name(self) -> &'static str {
        match self {
            Op::Init => "INIT",
            Op::SetTask => "SET_TASK",
            Op::Reset => "RESET",
            Op::Step => "STEP",
            Op::Crash => "CRASH",
        }
    }
}

/// How a worker answered.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[repr(u8)]
pub enum Status {
    Ok = 0,
    /// A Python exception; the payload is its traceback.
    Raised = 1,
}

impl Status {
    pub const ALL: [Status; 2] = [Status::Ok, Status::Raised];

    /// The member name in the Python worker's `Status` enum.
    pub fn python_name(self) -> &'static str {
        match self {
            Status::Ok => "OK",
            Status::Raised => "RAISED",
        }
    }
}

/// Write one frame of `parts` concatenated, and flush it (the other side is waiting for it).
pub fn write_frame(out: &mut impl Write, tag: u8, parts: &[&[u8]]) -> io::Result<()> {
    let len: usize = parts.iter().map(|p| p.len()).sum();
    out.write_all(&[tag])?;
    out.write_all(&(len as u32).to_le_bytes())?;
    for part in parts {
        out.write_all(part)?;
    }
    out.flush()
}

/// Read one frame's payload into `payload` and return its tag; None if the stream ended
/// before a frame began.
pub fn read_frame(input: &mut impl Read, payload: &mut Vec<u8>) -> io::Result<Option<u8>> {
    let mut header = [0u8; 5];
    match input.read_exact(&mut header) {
        Ok(()) => {}
        Err(e) if e.kind() == io::ErrorKind::UnexpectedEof => return Ok(None),
        Err(e) => return Err(e),
    }
    let len = u32::from_le_bytes(header[1..5].try_into().unwrap()) as usize;
    payload.resize(len, 0);
    input.read_exact(payload)?;
    Ok(Some(header[0]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_frame_reads_back_as_written_and_a_closed_stream_ends_cleanly() {
        let mut wire = Vec::new();
        write_frame(&mut wire, Op::SetTask as u8, &[&[1, 2], &[], &[3]]).unwrap();
        assert_eq!(wire, [1, 3, 0, 0, 0, 1, 2, 3]);
        let (mut input, mut payload) = (wire.as_slice(), Vec::new());
        assert_eq!(read_frame(&mut input, &mut payload).unwrap(), Some(Op::SetTask as u8));
        assert_eq!(payload, [1, 2, 3]);
        assert_eq!(read_frame(&mut input, &mut payload).unwrap(), None);
    }
}

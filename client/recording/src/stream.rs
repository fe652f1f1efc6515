//! A buffered reader that counts the bytes it has consumed, so that every error can name the
//! byte offset (relative to the start of the stream) where it happened.

use std::io::{self, BufRead, BufReader, Read};
use std::path::Path;

use super::RecordingError;

/// Buffer size for all readers: large enough that per-field reads are cheap memcpys.
const BUF_CAPACITY: usize = 64 * 1024;

/// Buffered reader that tracks how many bytes have been consumed from the stream start.
#[derive(Debug)]
pub(crate) struct Counted<R> {
    inner: BufReader<R>,
    offset: u64,
}

impl<R: Read> Counted<R> {
    pub(crate) fn new(reader: R) -> Self {
        Self {
            inner: BufReader::with_capacity(BUF_CAPACITY, reader),
            offset: 0,
        }
    }

    /// Bytes consumed so far.
    pub(crate) fn offset(&self) -> u64 {
        self.offset
    }

    fn advance(&mut self, n: usize) {
        self.offset = self
            .offset
            .saturating_add(u64::try_from(n).unwrap_or(u64::MAX));
    }

    /// Reads until `buf` is full or the stream ends; returns the number of bytes read
    /// (less than `buf.len()` only at the end of the stream).
    pub(crate) fn fill(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        let mut got = 0usize;
        while got < buf.len() {
            let Some(rest) = buf.get_mut(got..) else {
                break;
            };
            match self.inner.read(rest) {
                Ok(0) => break,
                // `min` guards against a `Read` impl that claims more than it was given.
                Ok(n) => got = got.saturating_add(n).min(buf.len()),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => {
                    self.advance(got);
                    return Err(e);
                }
            }
        }
        self.advance(got);
        Ok(got)
    }

    /// Reads exactly `N` bytes. `Ok(Err(got))` means the stream ended after `got` bytes.
    pub(crate) fn array<const N: usize>(&mut self) -> io::Result<Result<[u8; N], usize>> {
        let mut buf = [0u8; N];
        let got = self.fill(&mut buf)?;
        Ok(if got == N { Ok(buf) } else { Err(got) })
    }

    /// Skips up to `n` bytes; returns how many were skipped (less than `n` only at the end).
    pub(crate) fn skip(&mut self, n: u64) -> io::Result<u64> {
        let mut left = n;
        while left > 0 {
            let available = match self.inner.fill_buf() {
                Ok(b) => b.len(),
                Err(e) if e.kind() == io::ErrorKind::Interrupted => continue,
                Err(e) => return Err(e),
            };
            if available == 0 {
                break;
            }
            let take = usize::try_from(left).map_or(available, |l| l.min(available));
            self.inner.consume(take);
            self.advance(take);
            left = left.saturating_sub(u64::try_from(take).unwrap_or(u64::MAX));
        }
        Ok(n.saturating_sub(left))
    }

    /// Reads the next line (up to and including `\n`, at most `max` bytes) into `buf`,
    /// which it clears first, as UTF-8 text; `Ok(None)` at the end of the stream.
    ///
    /// # Errors
    /// [`RecordingError::Io`] naming `path`; `bad_line("line is longer than 64 KiB")` (the
    /// limit) for a line with no `\n` within `max` bytes, or `bad_line("line is not UTF-8
    /// text")`.
    pub(crate) fn text_line<'b>(
        &mut self,
        max: usize,
        buf: &'b mut Vec<u8>,
        path: &Path,
        bad_line: impl FnOnce(&str) -> RecordingError,
    ) -> Result<Option<&'b str>, RecordingError> {
        buf.clear();
        let cap = u64::try_from(max).unwrap_or(u64::MAX);
        let n = (&mut self.inner)
            .take(cap)
            .read_until(b'\n', buf)
            .map_err(|e| RecordingError::io(path, e))?;
        self.advance(n);
        if n == 0 {
            return Ok(None);
        }
        if buf.len() >= max && !buf.ends_with(b"\n") {
            let limit = if max.is_multiple_of(1 << 20) {
                format!("{} MiB", max >> 20)
            } else {
                format!("{} KiB", max >> 10)
            };
            return Err(bad_line(&format!("line is longer than {limit}")));
        }
        match std::str::from_utf8(buf) {
            Ok(text) => Ok(Some(text)),
            Err(_) => Err(bad_line("line is not UTF-8 text")),
        }
    }

    /// Appends up to `n` bytes to `out`, growing it as data arrives (so a bogus `n` costs
    /// no memory beyond what the stream really holds); returns the number of bytes read.
    pub(crate) fn read_up_to(&mut self, n: u64, out: &mut Vec<u8>) -> io::Result<usize> {
        let got = (&mut self.inner).take(n).read_to_end(out)?;
        self.advance(got);
        Ok(got)
    }
}

//! [`AlignedVec`]: a growable buffer whose first element starts a 64-byte cache line.
//!
//! An AMX tile row is 64 bytes. When a tile's rows start on cache lines each row is one line;
//! 16 bytes off, each row touches two, and the products run at less than half the rate (the
//! kernels bench measures both). The allocator promises only 16 bytes, so the hot operands
//! of the bf16 path (packed weights, activations, gradient buffers) live in this type.

use std::ops::{Deref, DerefMut};

/// The alignment [`AlignedVec`] guarantees, in bytes.
pub const LINE: usize = 64;

/// A buffer of `len` elements of `T` starting on a [`LINE`]-byte boundary. It grows like a
/// `Vec` ([`Self::resize`]) and reads and writes as a slice.
pub struct AlignedVec<T> {
    raw: Vec<T>,
    off: usize,
    len: usize,
}

impl<T: Copy + Default> AlignedVec<T> {
    /// An empty buffer (no allocation).
    pub const fn new() -> Self {
        Self {
            raw: Vec::new(),
            off: 0,
            len: 0,
        }
    }

    /// `len` elements of `value`.
    pub fn from_elem(value: T, len: usize) -> Self {
        let mut v = Self::new();
        v.resize(len, value);
        v
    }

    /// Sets the length to `len`: kept elements keep their values, new ones are `value`.
    /// Reallocates (and copies) only when the buffer has never been this long.
    pub fn resize(&mut self, len: usize, value: T) {
        if self.off + len > self.raw.len() {
            let size = std::mem::size_of::<T>().max(1);
            debug_assert!(LINE.is_multiple_of(size), "element size divides the line");
            let mut raw = vec![T::default(); len + LINE / size];
            let addr = raw.as_ptr() as usize;
            // Vec's buffer is aligned to T, so the distance to the next line is a whole
            // number of elements.
            let off = (LINE - addr % LINE) % LINE / size;
            raw[off..off + self.len].copy_from_slice(&self.raw[self.off..self.off + self.len]);
            self.raw = raw;
            self.off = off;
        }
        if len > self.len {
            self.raw[self.off + self.len..self.off + len].fill(value);
        }
        self.len = len;
    }

    /// Length 0 (the allocation stays).
    pub fn clear(&mut self) {
        self.len = 0;
    }
}

impl<T: Copy + Default> Default for AlignedVec<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: Copy + Default> Clone for AlignedVec<T> {
    /// A fresh, aligned copy (a derived clone would copy the offset into another allocation).
    fn clone(&self) -> Self {
        let mut v = Self::new();
        v.resize(self.len, T::default());
        v.copy_from_slice(self);
        v
    }
}

impl<T> std::fmt::Debug for AlignedVec<T> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "AlignedVec(len {})", self.len)
    }
}

impl<T> Deref for AlignedVec<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.raw[self.off..self.off + self.len]
    }
}

impl<T> DerefMut for AlignedVec<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        &mut self.raw[self.off..self.off + self.len]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn starts_on_a_line_keeps_values_across_growth_and_clones_aligned() {
        let mut v = AlignedVec::<u16>::from_elem(7, 3);
        assert_eq!(&v[..], &[7, 7, 7]);
        for len in [100, 5000, 50, 70_000] {
            let before: Vec<u16> = v.iter().copied().take(len).collect();
            v.resize(len, 9);
            assert_eq!(v.as_ptr() as usize % LINE, 0, "len {len}");
            assert_eq!(v.len(), len);
            assert_eq!(&v[..before.len()], &before[..], "kept values");
            assert!(v[before.len()..].iter().all(|&x| x == 9), "new values");
            v.iter_mut().enumerate().for_each(|(i, x)| *x = i as u16);
        }
        let c = v.clone();
        assert_eq!(c.as_ptr() as usize % LINE, 0);
        assert_eq!(&c[..], &v[..]);
        let mut f = AlignedVec::<f32>::new();
        assert!(f.is_empty());
        f.resize(33, 1.5);
        assert_eq!(f.as_ptr() as usize % LINE, 0);
        f.clear();
        assert!(f.is_empty());
        f.resize(2, 0.0);
        assert_eq!(&f[..], &[0.0, 0.0], "cleared elements are refilled");
    }
}

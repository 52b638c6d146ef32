//! Policy weights on the wire: a version is cut into chunks of [`CHUNK_BYTES`] (below tonic's
//! default 4 MiB message limit whatever the network's width) by the learner ([`chunks`]) and
//! reassembled by an actor or any subscriber ([`Reassembler`]).

use crate::v1 as pb;

/// Bytes per chunk of a weights message.
pub const CHUNK_BYTES: usize = 1 << 20;

/// One version of the policy's weights (`ActingPolicy::load_weights` bytes).
#[derive(Debug, Clone, PartialEq)]
pub struct Weights {
    /// The version (the learner's update count).
    pub version: u64,
    /// The method of the network.
    pub method: String,
    /// The serialised variables.
    pub bytes: Vec<u8>,
}

/// The chunks of one version, in order.
pub fn chunks(w: &Weights) -> Vec<pb::PolicyWeights> {
    let parts: Vec<&[u8]> = if w.bytes.is_empty() {
        vec![&[]]
    } else {
        w.bytes.chunks(CHUNK_BYTES).collect()
    };
    let n = parts.len() as u32;
    parts
        .into_iter()
        .enumerate()
        .map(|(i, data)| pb::PolicyWeights {
            version: w.version,
            method: w.method.clone(),
            chunk: i as u32,
            chunks: n,
            total_bytes: w.bytes.len() as u64,
            data: data.to_vec(),
        })
        .collect()
}

/// Why a chunk stream did not make a version.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum ChunkError {
    /// A chunk arrived out of order or claims another count.
    #[error("chunk {chunk} of {chunks} of version {version} is out of order")]
    OutOfOrder {
        /// The version.
        version: u64,
        /// The chunk's index.
        chunk: u32,
        /// The chunks it claims.
        chunks: u32,
    },
    /// The bytes do not add up to `total_bytes`.
    #[error("version {version} has {got} bytes, it announced {want}")]
    Size {
        /// The version.
        version: u64,
        /// Announced.
        want: u64,
        /// Received.
        got: u64,
    },
}

/// Joins chunks back into versions; a chunk of a new version drops a half-received older one.
#[derive(Debug, Default)]
pub struct Reassembler {
    /// The version being received: its first chunk's header, the bytes so far, the next index.
    current: Option<(pb::PolicyWeights, Vec<u8>, u32)>,
}

impl Reassembler {
    /// Takes one chunk; a version once all its chunks are in.
    pub fn push(&mut self, c: pb::PolicyWeights) -> Result<Option<Weights>, ChunkError> {
        let out_of_order = ChunkError::OutOfOrder {
            version: c.version,
            chunk: c.chunk,
            chunks: c.chunks,
        };
        let same_version = self
            .current
            .as_ref()
            .is_some_and(|(head, _, _)| head.version == c.version);
        if !same_version {
            // A new version starts with chunk 0; whatever was half received is dropped.
            self.current = None;
            if c.chunk != 0 || c.chunks == 0 {
                return Err(out_of_order);
            }
            let head = pb::PolicyWeights {
                data: Vec::new(),
                ..c.clone()
            };
            let cap = c.total_bytes.min(1 << 30) as usize;
            self.current = Some((head, Vec::with_capacity(cap), 0));
        }
        let (head, buf, next) = self.current.as_mut().expect("set above");
        if c.chunks != head.chunks || c.chunk != *next {
            self.current = None;
            return Err(out_of_order);
        }
        buf.extend_from_slice(&c.data);
        *next += 1;
        if *next < head.chunks {
            return Ok(None);
        }
        let (head, bytes, _) = self.current.take().expect("set above");
        if bytes.len() as u64 != head.total_bytes {
            return Err(ChunkError::Size {
                version: head.version,
                want: head.total_bytes,
                got: bytes.len() as u64,
            });
        }
        Ok(Some(Weights {
            version: head.version,
            method: head.method,
            bytes,
        }))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn weights(n: usize, version: u64) -> Weights {
        Weights {
            version,
            method: "hybrid-masac".into(),
            bytes: (0..n).map(|i| (i % 251) as u8).collect(),
        }
    }

    #[test]
    fn chunks_reassemble_into_the_same_weights() {
        for n in [0, 1, CHUNK_BYTES - 1, CHUNK_BYTES, 3 * CHUNK_BYTES + 17] {
            let w = weights(n, 4);
            let mut sut = Reassembler::default();
            let parts = chunks(&w);
            let last = parts.len() - 1;
            for (i, c) in parts.into_iter().enumerate() {
                let out = sut.push(c).unwrap();
                assert_eq!(out.is_some(), i == last, "{n} bytes, chunk {i}");
                if let Some(got) = out {
                    assert_eq!(got, w);
                }
            }
        }
    }

    #[test]
    fn a_chunk_out_of_order_is_an_error_and_the_next_version_still_arrives() {
        let w = weights(2 * CHUNK_BYTES + 5, 7);
        let parts = chunks(&w);
        let mut sut = Reassembler::default();
        assert!(sut.push(parts[1].clone()).is_err());
        sut.push(parts[0].clone()).unwrap();
        assert!(sut.push(parts[2].clone()).is_err(), "chunk 1 was skipped");
        let next = weights(10, 8);
        let got = sut.push(chunks(&next).remove(0)).unwrap();
        assert_eq!(got, Some(next));
    }
}

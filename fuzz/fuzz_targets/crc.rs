//! CRC-16/ARC: running state equals one-shot, residue is zero, linearity over equal lengths.
#![no_main]

use emcal_ndi::{Crc16, crc16};
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let split = data.first().map_or(0, |&b| usize::from(b)).min(data.len());
    let mut c = Crc16::new();
    c.update(&data[..split]);
    c.update(&data[split..]);
    let whole = crc16(data);
    assert_eq!(c.value(), whole);
    let mut with_crc = data.to_vec();
    with_crc.extend_from_slice(&whole.to_le_bytes());
    assert_eq!(crc16(&with_crc), 0);
    let (a, b) = data.split_at(data.len() / 2);
    let b = &b[..a.len()];
    let x: Vec<u8> = a.iter().zip(b).map(|(p, q)| p ^ q).collect();
    assert_eq!(crc16(a) ^ crc16(b), crc16(&x));
});

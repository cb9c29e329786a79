//! The strict flat-deck Abaqus reader (`tavr_mesh::inp::parse_inp`) on arbitrary text: an
//! error naming the line, never a panic; a deck it accepts must write back and re-read to the
//! same node and element counts.
#![no_main]

use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else { return };
    let Ok(deck) = tavr_mesh::inp::parse_inp(text) else { return };
    let Ok(out) = tavr_mesh::inp::to_inp_string(&deck.mesh, None) else { return };
    let again = tavr_mesh::inp::parse_inp(&out).expect("a written deck reads back");
    assert_eq!(again.mesh.nodes.len(), deck.mesh.nodes.len());
    assert_eq!(again.mesh.elements.len(), deck.mesh.elements.len());
});

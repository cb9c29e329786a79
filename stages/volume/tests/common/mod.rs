//! What the DICOM tests share: a read volume checked against a `golden.json` written by a
//! fixture's generator script (checked there against dcm2niix / pydicom).

use tavr_volume::Volume;

/// Asserts `v`'s dims, its RAS affine (within `affine_tol` mm) and the sum of its voxels
/// against the golden `g`, and that every voxel is an integer HU; returns the voxels as the
/// golden's int16 values for further checks.
pub fn assert_matches_golden(v: &Volume, g: &serde_json::Value, affine_tol: f64) -> Vec<i16> {
    let dims: Vec<usize> = g["dims"]
        .as_array()
        .expect("dims")
        .iter()
        .map(|d| d.as_u64().expect("dim") as usize)
        .collect();
    assert_eq!(v.dims.to_vec(), dims);
    let mut worst = 0f64;
    for r in 0..4 {
        for c in 0..4 {
            let want = g["affine_ras"][r][c].as_f64().expect("affine");
            worst = worst.max((v.affine.0[r][c] - want).abs());
        }
    }
    assert!(
        worst <= affine_tol,
        "affine differs from the golden by {worst} mm"
    );
    // Every voxel is an integer HU: compare as the golden's int16 array.
    let ints: Vec<i16> = v.data.iter().map(|&x| x as i16).collect();
    assert!(v.data.iter().zip(&ints).all(|(&f, &i)| f == f32::from(i)));
    let sum: i64 = ints.iter().map(|&x| i64::from(x)).sum();
    assert_eq!(sum, g["sum"].as_i64().expect("sum"));
    ints
}

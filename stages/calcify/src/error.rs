//! Errors of the calcification stages.

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum CalcifyError {
    #[error("failed to read CT `{}`", path.display())]
    ReadVolume {
        path: PathBuf,
        #[source]
        source: tavr_volume::ReadError,
    },
    #[error("failed to read heart mesh `{}`", path.display())]
    ReadMesh {
        path: PathBuf,
        #[source]
        source: tavr_mesh::vtu::VtuError,
    },
    #[error("heart mesh `{}` has none of the components {wanted:?} (hint: check `band_components`)", path.display())]
    NoBandComponents { path: PathBuf, wanted: Vec<String> },
    #[error("calcium mask `{}` has dims {mask:?} but the CT has {ct:?}", path.display())]
    GridMismatch {
        path: PathBuf,
        mask: [usize; 3],
        ct: [usize; 3],
    },
    #[error("volume `{}` has a singular affine", path.display())]
    SingularAffine { path: PathBuf },
    #[error("failed to write `{}`", path.display())]
    Write {
        path: PathBuf,
        #[source]
        source: Box<dyn std::error::Error + Send + Sync>,
    },
    #[error(
        "calcium surface of study `{study}` is not tetrahedralisable: {what} (hint: raise grid_refine or target_edge_mm)"
    )]
    BadSurface { study: String, what: String },
    #[error(transparent)]
    Tetgen(#[from] tavr_tetgen_sys::TetgenError),
}

impl CalcifyError {
    /// The failure class ([`tavr_mesh::ErrorClass`]), over every variant.
    pub fn class(&self) -> tavr_mesh::ErrorClass {
        use tavr_mesh::ErrorClass as C;
        match self {
            CalcifyError::ReadVolume { source, .. } => {
                if source.is_invalid_input() {
                    C::Input
                } else {
                    C::External
                }
            }
            CalcifyError::ReadMesh { .. }
            | CalcifyError::NoBandComponents { .. }
            | CalcifyError::GridMismatch { .. }
            | CalcifyError::SingularAffine { .. } => C::Input,
            CalcifyError::Write { .. } => C::External,
            CalcifyError::BadSurface { .. } | CalcifyError::Tetgen(_) => C::Numerical,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tavr_mesh::ErrorClass;

    #[test]
    fn errors_classify_themselves() {
        let write = CalcifyError::Write {
            path: "a".into(),
            source: Box::new(std::io::Error::other("disk")),
        };
        assert_eq!(write.class(), ErrorClass::External);
        let surface = CalcifyError::BadSurface {
            study: "s".into(),
            what: "w".into(),
        };
        assert_eq!(surface.class(), ErrorClass::Numerical);
        let grid = CalcifyError::GridMismatch {
            path: "m".into(),
            mask: [1; 3],
            ct: [2; 3],
        };
        assert_eq!(grid.class(), ErrorClass::Input);
    }
}

//! Reading one attribute of a data set (a file's top level or a sequence item) with the
//! error rules of [`super`]: a malformed value is refused naming the file and the tag; the
//! `lenient_` readers are for optional facts, where an unreadable value is no value.

use std::path::Path;

use dicom_object::InMemDicomObject;
use dicom_object::mem::InMemElement;

use crate::error::ReadError;

fn bad_tag(path: &Path, name: &'static str, reason: impl ToString) -> ReadError {
    ReadError::DicomBadTag {
        path: path.to_owned(),
        tag: name,
        reason: reason.to_string(),
    }
}

/// The element `tag` (`name` in errors), `None` when absent.
fn element<'a>(
    obj: &'a InMemDicomObject,
    path: &Path,
    tag: dicom_core::Tag,
    name: &'static str,
) -> Result<Option<&'a InMemElement>, ReadError> {
    obj.element_opt(tag).map_err(|e| bad_tag(path, name, e))
}

/// A text attribute, trimmed of spaces and NULs; `None` when absent.
pub(super) fn opt_str(
    obj: &InMemDicomObject,
    path: &Path,
    tag: dicom_core::Tag,
    name: &'static str,
) -> Result<Option<String>, ReadError> {
    let Some(e) = element(obj, path, tag, name)? else {
        return Ok(None);
    };
    let s = e.to_str().map_err(|err| bad_tag(path, name, err))?;
    Ok(Some(
        s.trim_matches(|c: char| c.is_whitespace() || c == '\0')
            .to_owned(),
    ))
}

/// Exactly `n` finite numbers; `None` when absent.
pub(super) fn floats(
    obj: &InMemDicomObject,
    path: &Path,
    tag: dicom_core::Tag,
    name: &'static str,
    n: usize,
) -> Result<Option<Vec<f64>>, ReadError> {
    let Some(e) = element(obj, path, tag, name)? else {
        return Ok(None);
    };
    let v = e
        .to_multi_float64()
        .map_err(|err| bad_tag(path, name, err))?;
    if v.len() != n {
        return Err(bad_tag(
            path,
            name,
            format!("{} value(s), expected {n}", v.len()),
        ));
    }
    if let Some(x) = v.iter().find(|x| !x.is_finite()) {
        return Err(bad_tag(path, name, format!("value {x} is not finite")));
    }
    Ok(Some(v))
}

/// A value that must be there: `tag` named as missing otherwise.
pub(super) fn required<T>(v: Option<T>, path: &Path, tag: &'static str) -> Result<T, ReadError> {
    v.ok_or_else(|| ReadError::DicomMissingTag {
        path: path.to_owned(),
        tag,
    })
}

/// An unsigned integer; `None` when absent.
pub(super) fn uint(
    obj: &InMemDicomObject,
    path: &Path,
    tag: dicom_core::Tag,
    name: &'static str,
) -> Result<Option<u32>, ReadError> {
    let Some(e) = element(obj, path, tag, name)? else {
        return Ok(None);
    };
    e.to_int::<u32>()
        .map(Some)
        .map_err(|err| bad_tag(path, name, err))
}

/// A text attribute as read, or `None` when absent or unreadable (for optional facts only).
pub(super) fn lenient_str(obj: &InMemDicomObject, tag: dicom_core::Tag) -> Option<String> {
    let e = obj.element_opt(tag).ok()??;
    let s = e.to_str().ok()?;
    Some(
        s.trim_matches(|c: char| c.is_whitespace() || c == '\0')
            .to_owned(),
    )
}

/// A numeric attribute's first value, or `None` when absent or unreadable.
pub(super) fn lenient_f64(obj: &InMemDicomObject, tag: dicom_core::Tag) -> Option<f64> {
    let e = obj.element_opt(tag).ok()??;
    e.to_float64().ok().filter(|v| v.is_finite())
}

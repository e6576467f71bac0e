//! Small HDF5 writing helpers shared by the synthetic-data writer, its ground-truth side files,
//! the extraction job and the robomimic sidecars.

use crate::error::{err, Result};
use hdf5::types::VarLenUnicode;
use hdf5::H5Type;

/// A scalar attribute (int64 for Python ints, as h5py writes them; u64 for seeds).
pub fn scalar_attr<T: H5Type>(loc: &hdf5::Location, name: &str, v: T) -> Result<()> {
    loc.new_attr::<T>()
        .shape(())
        .create(name)?
        .write_scalar(&v)?;
    Ok(())
}

/// A scalar variable-length UTF-8 string attribute (what h5py writes for a Python `str`).
pub fn vlen_str_attr(loc: &hdf5::Location, name: &str, value: &str) -> Result<()> {
    let v: VarLenUnicode = value.parse().map_err(|e| err!("attribute {name}: {e}"))?;
    loc.new_attr::<VarLenUnicode>()
        .shape(())
        .create(name)?
        .write_scalar(&v)?;
    Ok(())
}

/// A group without timestamps in its object header, so that reruns write byte-identical files.
pub fn untimed_group(parent: &hdf5::Group, name: &str) -> Result<hdf5::Group> {
    Ok(parent
        .create_group_builder()
        .obj_track_times(false)
        .create(name)?)
}

//! Binary little-endian PLY output of labelled triangle meshes, laid out like ScanNet's
//! `*_vh_clean_2.labels.ply` (x y z float, red green blue alpha uchar, label ushort,
//! faces as `list uchar int`), plus an `instance` ushort per vertex when the mesh has them.
//! Files are written to a temporary name and renamed, so a reader never sees half a file.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use crate::mesh::TriMesh;
use crate::{Error, Result};

fn io_err(path: &Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |source| Error::Io { path: path.to_path_buf(), source }
}

/// Writes `mesh` to `path` atomically.
pub fn write_labelled_mesh(path: &Path, mesh: &TriMesh) -> Result<()> {
    let n = mesh.vertices.len();
    let with_instances = !mesh.instances.is_empty();
    if mesh.colors.len() != n || mesh.labels.len() != n || (with_instances && mesh.instances.len() != n) {
        return Err(Error::invalid("mesh attribute arrays must have one entry per vertex"));
    }
    if let Some(bad) = mesh.faces.iter().flatten().find(|&&i| i as usize >= n) {
        return Err(Error::invalid(format!("face refers to vertex {bad}, but the mesh has {n} vertices")));
    }
    let tmp = path.with_extension("ply.tmp");
    let file = File::create(&tmp).map_err(io_err(&tmp))?;
    let mut out = BufWriter::with_capacity(1 << 20, file);
    let header = format!(
        "ply\nformat binary_little_endian 1.0\ncomment written by semlaps\nelement vertex {n}\n\
         property float x\nproperty float y\nproperty float z\n\
         property uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\n\
         property ushort label\n{}\
         element face {}\nproperty list uchar int vertex_indices\nend_header\n",
        if with_instances { "property ushort instance\n" } else { "" },
        mesh.faces.len()
    );
    let write = |out: &mut BufWriter<File>| -> std::io::Result<()> {
        out.write_all(header.as_bytes())?;
        for i in 0..n {
            for c in mesh.vertices[i] {
                out.write_all(&c.to_le_bytes())?;
            }
            out.write_all(&mesh.colors[i])?;
            out.write_all(&[255])?;
            out.write_all(&mesh.labels[i].to_le_bytes())?;
            if with_instances {
                out.write_all(&mesh.instances[i].to_le_bytes())?;
            }
        }
        for f in &mesh.faces {
            out.write_all(&[3])?;
            for &i in f {
                out.write_all(&(i as i32).to_le_bytes())?;
            }
        }
        out.flush()?;
        out.get_ref().sync_all()
    };
    write(&mut out).map_err(io_err(&tmp))?;
    drop(out);
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn writes_header_and_body_of_the_right_size() {
        let mesh = TriMesh {
            vertices: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]],
            faces: vec![[0, 1, 2]],
            colors: vec![[255, 0, 0]; 3],
            labels: vec![1, 2, 3],
            instances: vec![4, 5, 6],
        };
        let dir = std::env::temp_dir().join(format!("semlaps-ply-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("m.ply");
        write_labelled_mesh(&path, &mesh).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let end = bytes.windows(11).position(|w| w == b"end_header\n").unwrap() + 11;
        assert_eq!(bytes.len() - end, 3 * (12 + 4 + 4) + (1 + 12));
        assert!(!dir.join("m.ply.tmp").exists());
        let bad = TriMesh { faces: vec![[0, 1, 7]], ..mesh };
        assert!(write_labelled_mesh(&path, &bad).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
